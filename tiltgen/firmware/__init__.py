"""From a partition to firmware: point location (the search tree, :mod:`.search_tree`, and the
active-set search, :mod:`.active_set`), the C generator (:mod:`.codegen`, templates in the
repository's ``templates/``; :mod:`.precision` decides whether float is allowed, :mod:`.status`
holds the firmware's statuses) and the cffi harness that compiles the C for Python
(:mod:`.build`)."""
