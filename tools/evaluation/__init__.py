"""`rcs evaluate`: the paper's in-silico and in-RCS experiments for every compensator, against
the oracle, with a report and plots. `inprocess` is also the recorder of training data."""
