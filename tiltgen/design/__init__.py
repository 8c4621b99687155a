"""The tiltrotor design, paper sections 2-4: configuration -> Euler-Lagrange model -> equilibrium
-> reference -> linear error model -> terminal cost -> condensed MPC, whose output is the
solver-neutral mp-QP of :mod:`tiltgen.explicit.mpqp`. :func:`tiltgen.design.pipeline.design` runs
the stages for one configuration. Everything vehicle-specific lives here."""
