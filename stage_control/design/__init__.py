"""Design tools for P(I)D gains on stages with friction (thesis Ch. 4, App. E and F).

May import the core, controllers and stage_sim; no ROS.

* :mod:`stage_control.design.stability`: the gains ``Kc`` for which the
  friction-free closed loop is asymptotically stable (4.12-4.13), the
  Routh-Hurwitz test (App. F), Assumption 1 (Sec. 3.3.2) and the analytic
  equilibrium sets with friction (4.10-4.11, App. E).
* :mod:`stage_control.design.lmi`: the LMI conditions of Sec. 4.5 and App. G (circle
  criterion, KYP synthesis, Bendixson-like criterion) with cvxpy and Clarabel.
* :mod:`stage_control.design.batch`: many closed-loop runs at once, lanes of
  the compiled kernel that :func:`stage_control.simulation.simulate` runs too.
* :mod:`stage_control.design.sweep`: the simulation-based bifurcation analysis
  of Sec. 4.4 (equilibrium or limit cycle per gain and initial condition).
* :mod:`stage_control.design.reset_sweep`: Td1 of damped reset (4.21) chosen by
  a sweep over Td1 and alpha against plain reset PID (Sec. 4.6.2, Figs 4.13-4.15).
"""
