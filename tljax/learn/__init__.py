"""Outer loop: learn a constraint's MTA from labelled traces (TLNN, paper section 4.1; exact ILP).

Public API: :func:`fit_mta` and its :class:`FitResult`; :class:`TLNNConfig` for the TLNN's
hyperparameters. The pieces: ``features`` (prefix nodes, equation (4)), ``tlnn`` (flax output
layer, jitted Adam training), ``ilp`` (HiGHS Occam learner), ``cli`` (``python -m tljax
learn``), ``baselines`` (the RPNI and SAT DFA learners of Figure 4) and ``comparison`` (Figure
4's data and scores).
"""

from tljax.learn.fit import FitResult, TLNNConfig, fit_mta

__all__ = ["FitResult", "TLNNConfig", "fit_mta"]
