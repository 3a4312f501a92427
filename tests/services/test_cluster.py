"""The local router binds a free port without a check-then-bind race: a port taken between
``free_port`` and zenoh's bind is retried with another (``services.cluster.with_free_port``)."""

import pytest

from services import cluster

from helpers import bound_socket

pytestmark = pytest.mark.zenoh


def _first_port_taken(monkeypatch, taken):
    """``free_port`` returns ``taken`` first (as if another process had bound the port it found
    in the meantime), then free ports; returns the list of ports handed out."""
    picked = []
    real = cluster.free_port

    def pick():
        picked.append(taken if not picked else real())
        return picked[-1]

    monkeypatch.setattr(cluster, "free_port", pick)
    return picked


def test_a_port_taken_before_the_router_binds_it_is_retried(monkeypatch):
    with bound_socket() as held:
        taken = held.getsockname()[1]
        picked = _first_port_taken(monkeypatch, taken)
        endpoint, session = cluster.open_local_router()
        try:
            assert len(picked) == 2 and picked[0] == taken
            assert endpoint == f"tcp/127.0.0.1:{picked[1]}"
            assert not session.is_closed()
        finally:
            session.close()


def test_zenoh_reports_a_taken_port_as_address_in_use():
    from micro_worker.service.transport import ZenohSettings, open_session

    with bound_socket() as held:
        endpoint = f"tcp/127.0.0.1:{held.getsockname()[1]}"
        with pytest.raises(Exception) as info:
            open_session(ZenohSettings(mode="router", listen=(endpoint,))).close()
    assert cluster.port_in_use(info.value)


def test_other_errors_are_not_retried_and_attempts_are_bounded(monkeypatch):
    calls = []

    def fails(port):
        calls.append(port)
        raise ValueError("bad configuration")

    with pytest.raises(ValueError, match="bad configuration"):
        cluster.with_free_port(fails)
    assert len(calls) == 1

    def always_taken(port):
        calls.append(port)
        raise OSError(98, "Address already in use")

    calls.clear()
    with pytest.raises(OSError, match="Address already in use"):
        cluster.with_free_port(always_taken, attempts=3)
    assert len(calls) == 3


@pytest.mark.slow
def test_local_deployment_starts_when_its_first_port_is_taken(monkeypatch, tmp_path):
    with bound_socket() as held:
        taken = held.getsockname()[1]
        picked = _first_port_taken(monkeypatch, taken)
        with cluster.LocalDeployment(1, tmp_path / "store", start_timeout_s=120) as d:
            assert d.endpoint == f"tcp/127.0.0.1:{picked[1]}"
            assert len(d.dispatcher.alive()) == 1
