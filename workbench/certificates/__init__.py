"""Terminal-penalty certificates, one module per concept.

``team``        the team's linear algebra: selections, stacked and lifted matrices, sampling
``sdp``         affine matrix maps assembled into one LMI for cvxpy + Clarabel
``continuous``  the paper's continuous-time inequality (expected attack)
``mean_square`` the condition for the sampled plant (the default)
``checks``      checks that do not trust the solver (mean-square radius, Monte Carlo, closed loop)
``feedback``    linear state feedback as a controller and as an attack (for the closed-loop check)
``diagnosis``   why no certificate exists, in words
``result``      the result objects

The entry point is :mod:`workbench.terminal_penalty`.
"""
