"""The discrepancy analysis behind `rcs analyze`: what the baseline plant gets wrong, which
physical effect explains it, the extended plant, and its gain on held-out runs.

    data.py         step-log columns → arrays, run-blocked folds
    model.py        candidate models as parameter vectors; Student-t/ar1 likelihood
    fit.py          fitting, blocked cross-validation, stepwise selection, bootstrap
    diagnostics.py  binned residuals, Ljung–Box, bias and periodicity tests
    core.py         the whole analysis of one step log
    report.py       OUT.json, markdown report and PNG plots
    paper.py        `rcs analyze --paper`: the calibration to the paper's measurements
"""
