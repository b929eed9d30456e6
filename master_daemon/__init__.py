"""The master daemon (operator's Pi): samples the handle, cuts motion into discrete steps and
streams them to the slave one at a time, waiting for each acknowledgement."""
