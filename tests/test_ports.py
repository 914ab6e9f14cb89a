"""The test servers' port picker: never a port an outgoing connection could be given meanwhile."""

import socket

import pytest

from tests import procs
from tests.procs import _ephemeral_low, free_port, free_ports

pytestmark = pytest.mark.skipif(procs._PORTS_SPAN < 1000,
                                reason="ephemeral range starts too low: the kernel picks ports")


def test_ports_are_outside_the_kernels_ephemeral_range_and_not_reused():
    low = _ephemeral_low()
    ports = [free_port() for _ in range(200)]
    assert len(set(ports)) == len(ports)
    assert all(20000 <= p < low for p in ports)


def test_a_held_port_is_skipped_and_a_run_of_ports_is_all_free(monkeypatch):
    base = free_ports(4)
    for p in range(base, base + 4):
        with socket.socket() as s:
            s.bind(("127.0.0.1", p))
    with socket.socket() as held:
        held.bind(("127.0.0.1", base + 1))
        monkeypatch.setattr(procs, "_cursor", base - procs._PORTS_LOW)
        assert free_port() == base
        assert free_port() == base + 2  # base + 1 is held
        monkeypatch.setattr(procs, "_cursor", base - procs._PORTS_LOW)
        # [base, base + 1] is not all free; the next run tried is [base + 2, base + 3]
        assert free_ports(2) == base + 2


def test_runs_do_not_wrap_and_no_port_is_handed_out_twice(monkeypatch):
    span = procs._PORTS_SPAN
    monkeypatch.setattr(procs, "_cursor", span - 3)  # 3 ports before the end
    run = free_ports(4)  # there it would wrap: it starts again from the range's first port
    low = procs._PORTS_LOW
    assert low <= run and run + 4 <= low + span - 3
    singles = [free_port(), free_port()]
    assert not any(run <= p < run + 4 for p in singles), (run, singles)
