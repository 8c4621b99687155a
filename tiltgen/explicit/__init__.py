"""The general explicit-MPC machinery: the solver-neutral mp-QP (:mod:`.mpqp`), its QP solvers
(:mod:`.qp`), the exact mp-QP solver (:mod:`.solver`), the partition it returns
(:mod:`.partition`) and its verification (:mod:`.verify`). Nothing here knows the vehicle: any mp-QP
file can be solved."""
