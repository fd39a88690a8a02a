"""Progress reporter: rate, ETA and formatting on a fake clock; TTY-only terminal line; logging."""

import io
import logging

import pytest

from jaxugv.runtime.progress import Progress, format_duration


class FakeClock:
    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_format_duration():
    assert format_duration(0.4) == "0s"
    assert format_duration(59.4) == "59s"
    assert format_duration(65) == "1m05s"
    assert format_duration(3600 + 2 * 60 + 29) == "1h02m"
    assert format_duration(float("nan")) == "?"
    assert format_duration(float("inf")) == "?"


def test_rate_and_eta_exclude_the_compile_of_the_first_chunk(caplog):
    clock = FakeClock()
    log = logging.getLogger("t.progress")
    p = Progress(5, steps_per_lane=6 * 4000, clock=clock, log=log, interval=0.0)
    assert p.eta != p.eta  # unknown before the first chunk
    with caplog.at_level(logging.INFO, logger="t.progress"):
        clock.t += 30.0  # first chunk: 20 s of compile + 10 s of work
        p(0, range(10))
        assert p.eta == pytest.approx(4 * 30.0)  # only the first chunk to go by
        assert p.rate == pytest.approx(10 * 24000 / 30.0)  # all there is: compile included
        assert "UGV-steps/s (compile included) |" in p.line()
        clock.t += 10.0
        p(1, range(10))
        clock.t += 12.0
        p(2, range(10))
    # the chunks after the first: 20 lanes x 24000 UGV-steps in 22 s; ETA: 2 left x mean(10, 12)
    assert p.rate == pytest.approx(20 * 24000 / 22.0)
    assert p.eta == pytest.approx(2 * 11.0)
    assert p.line() == "chunk 3/5 (60%) | 2.18e+04 UGV-steps/s | elapsed 52s | ETA 22s"
    assert [r.getMessage() for r in caplog.records][-1] == p.line()
    assert len(caplog.records) == 3


def test_the_log_gets_a_line_every_interval_and_the_last_chunk():
    """100 chunks of 0.25 s: a log line once 5 s have passed since the last one (the first and
    the last chunk always: 1, 21, 41, 61, 81, 100), the terminal line redrawn at every chunk."""
    clock, tty = FakeClock(), Terminal()
    records = []
    log = logging.getLogger("t.throttle")
    handler = logging.Handler()
    handler.emit = records.append
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    p = Progress(100, 1, clock=clock, log=log, stream=tty, interval=5.0)
    for k in range(100):
        clock.t += 0.25
        p(k, [k])
    log.removeHandler(handler)
    logged = [int(r.getMessage().split()[1].split("/")[0]) for r in records]
    assert logged == [1, 21, 41, 61, 81, 100]
    assert tty.getvalue().count("\r") == 100


def test_resumed_chunks_count_as_done_but_not_in_the_rate():
    clock = FakeClock()
    p = Progress(4, steps_per_lane=100, clock=clock, log=None)
    p.skipped(0)
    p.skipped(1)
    clock.t += 8.0
    p(2, range(3))
    assert p.done == 3 and p.rate == pytest.approx(3 * 100 / 8.0)
    assert p.eta == pytest.approx(8.0)
    assert "chunk 3/4 (75%) (2 resumed)" in p.line()


def test_terminal_line_only_on_a_tty_and_quiet_when_disabled(caplog):
    clock = FakeClock()
    tty, pipe = Terminal(), io.StringIO()
    on_tty = Progress(2, 1, clock=clock, stream=tty, log=None)
    on_pipe = Progress(2, 1, clock=clock, stream=pipe, log=None)
    with caplog.at_level(logging.INFO):
        off = Progress(2, 1, clock=clock, stream=Terminal(), enabled=False)
        for p in (on_tty, on_pipe, off):
            clock.t += 1.0
            p(0, [0])
            clock.t += 1.0
            p(1, [1])
    assert pipe.getvalue() == "" and off.stream is None
    assert not [r for r in caplog.records if r.name == "jaxugv.runtime.progress"]
    text = tty.getvalue()
    assert text.count("\r") == 2 and text.endswith("\n") and text.count("\n") == 1  # redrawn
    assert "chunk 2/2 (100%)" in text.split("\r")[-1]


def test_the_terminal_is_redrawn_at_most_every_redraw_seconds_and_at_the_end():
    clock, tty = FakeClock(), Terminal()
    p = Progress(100, 1, clock=clock, stream=tty, log=None, redraw=0.2)
    for k in range(100):  # a chunk every 20 ms: 2 s in all
        clock.t += 0.02
        p(k, [k])
    text = tty.getvalue()
    assert 9 <= text.count("\r") <= 11  # every 0.2 s, the last chunk included
    assert "chunk 100/100 (100%)" in text.split("\r")[-1] and text.endswith("\n")


def test_in_scan_reports_give_samples_rate_and_eta_of_the_running_chunk(caplog):
    """A chunk of 2 lanes x 50 agents, 101 samples: reports at 10 and 30 samples 4 s apart are
    5 samples/s = 500 UGV-steps/s; the 71 samples left of this chunk and 101 of the next take
    172 / 5 = 34.4 s."""
    clock = FakeClock()
    log = logging.getLogger("t.scan")
    p = Progress(2, 50 * 100, clock=clock, log=log, interval=0.0, samples=101, chunk_lanes=2)
    with caplog.at_level(logging.INFO, logger="t.scan"):
        clock.t += 20.0  # the compile
        p.sample(10)
        clock.t += 4.0
        p.sample(30)
        p.sample(30)  # the same count from a second device: ignored
    assert len(caplog.messages) == 2
    assert caplog.messages[-1] == (
        "chunk 1/2 | sample 30/101 | 500 UGV-steps/s | elapsed 24s | ETA 34s"
    )
    p(0, range(2))  # the chunk ends: the next chunk's first report starts a new rate
    clock.t += 1.0
    p.sample(5)
    assert p.in_chunk == (clock.t, 5, 5)


@pytest.mark.slow
def test_the_scan_reports_its_samples_and_keeps_the_results():
    """``report_every = 3`` over 11 samples reports 3, 6, 9 (vmapped: once per call, the
    counter is not batched) and the metrics are bit for bit those without reports."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxugv
    from jaxugv.sim.online import simulate_metrics
    from jaxugv.sim.reporting import listening

    problem, params = jaxugv.scenario(n_agents=2, t_stop=0.1, scenario="nominal", seed=3)
    assert problem.n_steps == 10
    batch = jax.tree.map(lambda a: jnp.stack([a, a]), params)
    heard = []
    programs = {  # one compile each (a program with a host callback is never cached on disk)
        every: jax.jit(
            jax.vmap(lambda p, every=every: simulate_metrics(problem, p, report_every=every))
        )
        for every in (3, 0)
    }
    run = lambda every: programs[every](batch)
    with listening(heard.append):
        reported = jax.block_until_ready(run(3))
        jax.effects_barrier()
    plain = run(0)
    assert sorted(heard) == [3, 6, 9]
    for name, value in plain.items():
        np.testing.assert_array_equal(np.asarray(reported[name]), np.asarray(value), err_msg=name)
    with listening(None):  # no listener: the reports are dropped
        run(3)
        jax.effects_barrier()
    assert sorted(heard) == [3, 6, 9]
