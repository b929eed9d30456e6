"""`rcs evaluate`: the paper's in-silico and in-RCS experiments for every compensator, against
the oracle, with a report and plots, mostly through the slave's code path in one process
(`tools/inprocess.py`)."""
