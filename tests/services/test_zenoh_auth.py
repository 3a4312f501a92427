"""The worker network authenticates its sessions (zenoh user/password).

Reproduced on main 89e4b14 (issue 13, item 2): a process that declared
``fe2dem/alive/worker/rogue`` on a reachable router and answered solves with well-formed numbers
forged a job's step-0 reactions, and the README suggested ``fe2dem router --listen
tcp/0.0.0.0:7447`` with nothing to stop it.
"""

import time

import pytest

from micro_worker.service.keys import Keys
from micro_worker.service.transport import (
    PASSWORD_ENV,
    USER_ENV,
    ZenohSettings,
    credentials_from_env,
    is_loopback_endpoint,
    open_session,
)
from services.cli import main

from helpers import with_free_port

GOOD = ("fe2dem", "s3cret-1")
TIMEOUT = {"connect/timeout_ms": 1500}


@pytest.fixture
def secured_router(tmp_path, monkeypatch):
    """A router on a free loopback port admitting the users of its users file only."""
    for name in (USER_ENV, PASSWORD_ENV):
        monkeypatch.delenv(name, raising=False)
    users = tmp_path / "users.txt"
    users.write_text(f"# the deployment's sessions\n{GOOD[0]}:{GOOD[1]}\n")

    def start(port):
        endpoint = f"tcp/127.0.0.1:{port}"
        settings = ZenohSettings(mode="router", listen=(endpoint,), users_file=str(users))
        return endpoint, open_session(settings)

    endpoint, router = with_free_port(start)[1]
    try:
        yield endpoint
    finally:
        router.close()


def _peer(endpoint, credentials):
    return open_session(
        ZenohSettings(mode="peer", connect=(endpoint,), credentials=credentials, extra=TIMEOUT)
    )


def test_a_session_without_the_credentials_cannot_declare_a_worker(secured_router):
    keys = Keys("fe2dem")
    server = open_session(
        ZenohSettings(mode="client", connect=(secured_router,), credentials=GOOD, extra=TIMEOUT)
    )
    honest = _peer(secured_router, GOOD)
    rogues = [_peer(secured_router, None), _peer(secured_router, (GOOD[0], "guessed"))]
    tokens = [honest.liveliness().declare_token(keys.worker_alive("honest"))]
    tokens += [r.liveliness().declare_token(keys.worker_alive(f"rogue{k}")) for k, r in
               enumerate(rogues)]  # fmt: skip
    try:
        seen = set()
        for _ in range(20):  # the honest token arrives within the lease
            seen = {keys.worker_of(r.ok.key_expr) for r in
                    server.liveliness().get(keys.workers_alive, timeout=1.0) if r.ok}  # fmt: skip
            if "honest" in seen:
                break
            time.sleep(0.1)
        assert seen == {"honest"}
        # the rogue cannot publish to the deployment either
        got = []
        sub = server.declare_subscriber("fe2dem/progress/**", lambda s: got.append(s))
        time.sleep(0.3)
        for r in rogues:
            r.put("fe2dem/progress/job1", b"forged")
        honest.put("fe2dem/progress/job1", b"real")
        time.sleep(0.5)
        assert [s.payload.to_bytes() for s in got] == [b"real"]
        sub.undeclare()
    finally:
        for t in tokens:
            t.undeclare()
        for s in (*rogues, honest, server):
            s.close()


def test_a_client_without_the_credentials_is_refused(secured_router):
    with pytest.raises(Exception, match="Unable to connect"):
        open_session(ZenohSettings(mode="client", connect=(secured_router,), extra=TIMEOUT))


def test_credentials_come_from_the_environment_and_are_checked(monkeypatch):
    assert credentials_from_env({}) is None
    assert credentials_from_env({USER_ENV: "u", PASSWORD_ENV: "p"}) == ("u", "p")
    with pytest.raises(ValueError, match=PASSWORD_ENV):
        credentials_from_env({USER_ENV: "u"})
    with pytest.raises(ValueError, match=USER_ENV):
        credentials_from_env({USER_ENV: "a:b", PASSWORD_ENV: "p"})
    monkeypatch.setenv(USER_ENV, GOOD[0])
    monkeypatch.setenv(PASSWORD_ENV, GOOD[1])
    settings = ZenohSettings(mode="client", connect=("tcp/127.0.0.1:7447",))
    assert settings.credentials == GOOD and GOOD[1] not in repr(settings)


@pytest.mark.parametrize(
    ("endpoint", "loopback"),
    [
        ("tcp/127.0.0.1:7447", True),
        ("tcp/localhost:7447", True),
        ("tcp/[::1]:7447", True),
        ("tcp/0.0.0.0:7447", False),
        ("tcp/10.1.2.3:7447", False),
        ("tcp/[::]:7447", False),
    ],
)
def test_loopback_endpoints(endpoint, loopback):
    assert is_loopback_endpoint(endpoint) is loopback


def test_the_router_refuses_to_listen_beyond_loopback_unauthenticated(
    tmp_path, monkeypatch, capsys
):
    for name in (USER_ENV, PASSWORD_ENV):
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(SystemExit) as exit_info:
        main(["router", "--listen", "tcp/0.0.0.0:17999"])
    assert exit_info.value.code != 0
    err = capsys.readouterr().err
    assert "--users-file" in err and USER_ENV in err and "tcp/0.0.0.0:17999" in err
    bad = tmp_path / "users.txt"
    bad.write_text("fe2dem s3cret\n")
    with pytest.raises(SystemExit):
        main(["router", "--listen", "tcp/0.0.0.0:17999", "--users-file", str(bad)])
    assert "line 1 is not user:password" in capsys.readouterr().err


def test_the_routers_users_never_stay_on_disk(tmp_path, monkeypatch):
    """zenoh reads its users from a file: written for the session's opening (mode 0600) and
    deleted right after, so no password is left in the temporary folder."""
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    seen = []
    real_open = __import__("zenoh").open

    def spying_open(conf):
        files = list(tmp_path.glob("fe2dem-zenoh-users-*"))
        seen.extend((f.read_text(), f.stat().st_mode & 0o777) for f in files)
        return real_open(conf)

    monkeypatch.setattr("micro_worker.service.transport.zenoh.open", spying_open)

    def start(port):
        settings = ZenohSettings(mode="router", listen=(f"tcp/127.0.0.1:{port}",), credentials=GOOD)
        return open_session(settings)

    router = with_free_port(start)[1]
    try:
        assert seen == [(f"{GOOD[0]}:{GOOD[1]}\n", 0o600)]
        assert not list(tmp_path.glob("fe2dem-zenoh-users-*"))
    finally:
        router.close()


def test_a_workers_own_listen_endpoint_is_no_way_around_the_check(secured_router):
    """A worker (a peer) that also listens admits only the deployment's users there: a rogue
    connecting to that endpoint instead of the router's is refused too."""

    def start(port):
        endpoint = f"tcp/127.0.0.1:{port}"
        settings = ZenohSettings(
            mode="peer", connect=(secured_router,), listen=(endpoint,), credentials=GOOD,
            extra=TIMEOUT,
        )  # fmt: skip
        return endpoint, open_session(settings)

    endpoint, worker = with_free_port(start)[1]
    try:
        with pytest.raises(Exception, match="Unable to connect"):
            open_session(ZenohSettings(mode="client", connect=(endpoint,), extra=TIMEOUT))
        friend = open_session(  # a loaded machine may take more than the rogue's 1.5 s
            ZenohSettings(
                mode="client",
                connect=(endpoint,),
                credentials=GOOD,
                extra={"connect/timeout_ms": 10_000},
            )  # fmt: skip
        )
        friend.close()
    finally:
        worker.close()


@pytest.mark.parametrize("mode", ["router", "peer", "client"])
def test_no_session_listens_beyond_loopback_unauthenticated(mode, monkeypatch):
    """Not only the router: a worker's or the API's own ``--listen`` beyond loopback without
    credentials would admit anyone (found in review: a rogue peer declared a worker there)."""
    for name in (USER_ENV, PASSWORD_ENV):
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(ValueError, match=rf"--listen tcp/0.0.0.0:7447: .*{USER_ENV}"):
        ZenohSettings(mode=mode, listen=("tcp/0.0.0.0:7447",))
    # loopback, or with credentials, is fine
    ZenohSettings(mode=mode, listen=("tcp/127.0.0.1:7447",))
    ZenohSettings(mode=mode, listen=("tcp/0.0.0.0:7447",), credentials=GOOD)


def test_fe2dem_worker_refuses_to_listen_beyond_loopback_unauthenticated(
    tmp_path, monkeypatch, capsys
):
    for name in (USER_ENV, PASSWORD_ENV):
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(SystemExit):
        main(
            ["worker", "--listen", "tcp/0.0.0.0:17998", "--connect", "tcp/127.0.0.1:17997",
             "--store", str(tmp_path)]
        )  # fmt: skip
    err = capsys.readouterr().err
    assert "tcp/0.0.0.0:17998" in err and PASSWORD_ENV in err
