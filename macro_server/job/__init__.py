"""Jobs: the job file's schema, the run, its checkpoints and its output."""

import importlib


def __getattr__(name):
    # the run pulls in the FE, the RVE and h5py: imported when a name of it is asked for
    return getattr(importlib.import_module("macro_server.job.runner"), name)
