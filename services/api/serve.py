"""Run the REST job service: settings → zenoh session and dispatcher → application → uvicorn.

    serve(ApiSettings(store=..., connect=("tcp/127.0.0.1:7447",)))   # a deployment's workers
    serve(ApiSettings(store=..., workers=2))                           # router + 2 workers here

A router, workers serving the store and one service make a complete deployment: the
service's zenoh session carries a :class:`macro_server.distributed.dispatch.Dispatcher`
through which the queued RVE jobs are evaluated. ``fe2dem api`` (:mod:`services.cli.api`)
parses the command line into :class:`~services.api.config.ApiSettings` and calls
:func:`serve`.
"""

from __future__ import annotations

import logging

from services.api.config import ApiSettings, SettingsError

log = logging.getLogger("fe2dem.api")


def serve(settings: ApiSettings) -> int:
    """Serve until SIGTERM/SIGINT; returns the exit status (0: served and stopped, 1: the
    server did not start). Raises :class:`SettingsError` when the store cannot be created
    or the zenoh endpoints are invalid."""
    try:
        settings.store.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SettingsError(
            f"--store: cannot create {settings.store} ({exc.strerror or exc})"
        ) from None
    if settings.workers > 0:
        return _with_local_deployment(settings)
    from macro_server.distributed.dispatch import Dispatcher
    from micro_worker.service.keys import Keys
    from micro_worker.service.transport import ZenohSettings, open_session

    try:
        mode = "peer" if settings.listen else "client"
        zenoh_settings = ZenohSettings(
            mode=mode,
            connect=settings.connect,
            listen=settings.listen,
            config_file=settings.zenoh_config,
        )
    except ValueError as exc:
        raise SettingsError(str(exc)) from None
    keys = Keys(settings.namespace)
    session = open_session(zenoh_settings)
    dispatcher = None
    try:
        dispatcher = Dispatcher(session, keys)
        return serve_on(settings, session, dispatcher, keys)
    finally:
        if dispatcher is not None:
            dispatcher.close()
        session.close()


def _with_local_deployment(settings: ApiSettings) -> int:
    from services.cluster import LocalDeployment

    with LocalDeployment(
        settings.workers, settings.store, namespace=settings.namespace, quiet=False
    ) as deployment:
        log.info(
            "local deployment: router on %s, %d worker(s)", deployment.endpoint, settings.workers
        )
        return serve_on(settings, deployment.session, deployment.dispatcher, deployment.keys)


def _make_server(config, on_exit):
    """uvicorn's server, calling ``on_exit`` as soon as it is asked to exit (the open event
    streams end then, so that the graceful shutdown does not wait for them)."""
    import uvicorn

    class Server(uvicorn.Server):
        def handle_exit(self, sig, frame):
            on_exit()
            super().handle_exit(sig, frame)

    return Server(config)


def uvicorn_config(app, settings: ApiSettings):
    """uvicorn's configuration of the service's ``app`` on ``settings``' address: the h11
    protocol with the request-read timeout and the connection limit of
    :func:`services.api.guard.guarded_h11`, the keep-alive timeout, and no
    ``X-Forwarded-For`` trust (the token back-off counts the peer's address); the
    ``root_path`` of a prefix-stripping proxy (uvicorn puts it before every request's path,
    and the routes match below it)."""
    import uvicorn

    from services.api.guard import guarded_h11

    return uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        http=guarded_h11(settings.request_timeout_s, settings.max_connections),
        timeout_keep_alive=settings.keep_alive_s,
        proxy_headers=False,
        root_path=settings.root_path,
        timeout_graceful_shutdown=5,
        log_level=settings.log_level.lower(),
    )


def serve_on(settings: ApiSettings, session, dispatcher, keys) -> int:
    """uvicorn on the application over an open zenoh ``session`` and ``dispatcher`` until it
    is asked to stop; the job manager is stopped too. Returns 0 once served, 1 when the
    server did not start."""
    from services.api.app import create_app
    from services.api.manager import JobManager
    from services.cluster import stop_on_signals

    manager = JobManager(settings.store, dispatcher=dispatcher, session=session, keys=keys)
    app = create_app(settings, manager)
    server = _make_server(uvicorn_config(app, settings), on_exit=manager.end_streams)
    # uvicorn re-raises the signal it caught once it has shut down, under the handlers that
    # were there before it: ours only set an event, so the callers' finally-blocks run (the
    # zenoh session must be closed) and the exit status is 0
    stop_on_signals()
    try:
        server.run()
    finally:
        manager.stop()
    return 0 if server.started else 1
