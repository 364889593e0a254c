from shared.clock import SimClock
from shared.scheduler import Scheduler


def test_periodic_tasks_interleave_in_time_order_deterministically():
    log = []
    s = Scheduler(SimClock())
    s.every("cam", 1 / 30, lambda t: log.append(("cam", round(t, 4))))
    s.every("oct", 0.01, lambda t: log.append(("oct", round(t, 4))))
    s.at(0.05, lambda t: log.append(("goal", t)), "goal")
    s.run(0.1)
    assert s.counts == {"cam": 4, "oct": 11, "goal": 1}
    times = [t for _, t in log]
    assert times == sorted(times)
    assert s.clock.now() == 0.1


def test_stop_predicate_and_cancel():
    s = Scheduler(SimClock())
    n = []
    ev = s.every("a", 0.1, lambda t: n.append(t))
    assert s.run(10.0, stop=lambda: len(n) >= 3) < 0.3
    ev.cancelled = True
    s.run(20.0)
    assert len(n) == 3
