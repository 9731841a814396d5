"""Estimation (paper Sec. II-B): reference, loss, adjoints, the least-squares problem, the solver, localization,
uncertainty."""
