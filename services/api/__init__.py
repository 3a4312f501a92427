"""The REST job service of fe2dem (``fe2dem api``).

Layout (after the FastAPI full-stack template):

* :mod:`.config`     — :class:`~.config.ApiSettings` (store, address, token, limits, zenoh);
* :mod:`.manager`    — :class:`~.manager.JobManager`: job records on disk, the FIFO queue,
  the runner thread (the macro server), cancel events, progress fan-out;
* :mod:`.models`     — the response models;
* :mod:`.deps`       — typed dependencies (the manager, the settings, the bearer token);
* :mod:`.routes`     — the path operations;
* :mod:`.app`        — :func:`~.app.create_app` (middleware, error handlers, lifespan);
* :mod:`.serve`      — :func:`~.serve.serve`: settings → zenoh session and dispatcher → app
  → uvicorn (the ``fe2dem api`` options are parsed in :mod:`services.cli.api`).

Importing this package is cheap: FastAPI and zenoh are imported by the modules that need them.
"""
