"""Outer loop: learn a constraint's MTA from labelled traces (TLNN, paper section 4.1; exact ILP).

Public API: :func:`fit_mta` and its :class:`FitResult`; :class:`TLNNConfig` for the TLNN's
hyperparameters. The pieces: ``features`` (prefix nodes, equation (4)), ``tlnn`` (flax output
layer, jitted Adam training), ``ilp`` (HiGHS Occam learner), ``cli`` (``python -m tljax learn``).
"""

from tljax.learn.fit import FitResult, TLNNConfig, fit_mta

__all__ = ["FitResult", "TLNNConfig", "fit_mta"]
