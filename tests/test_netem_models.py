"""Statistics of each link model against its settings, with fixed seeds."""

from __future__ import annotations

import numpy as np
import pytest
from fdir.netem.links import LinkSettings, NetemLink, link_rng

N = 20_000


def _run(settings: LinkSettings, n: int = N, seed: int = 1, gap: float = 0.01,
         size: int = 0) -> list[tuple[float, tuple[float, ...], bool, bool]]:
    model = NetemLink(settings, link_rng(seed, 1, 2))
    out = []
    for k in range(n):
        t = k * gap
        d = model.transmit(t, size)
        out.append((t, d.times, d.duplicated, d.reordered))
    return out


def test_bernoulli_loss_rate() -> None:
    lost = sum(not times for _, times, _, _ in _run(LinkSettings(loss=0.2)))
    assert lost / N == pytest.approx(0.2, abs=0.015)


def test_gilbert_elliott_burst_length_and_rate() -> None:
    p, r = 0.05, 0.25
    lost = [not times for _, times, _, _ in _run(LinkSettings(ge_p=p, ge_r=r), n=50_000)]
    bursts, run = [], 0
    for x in lost:
        if x:
            run += 1
        elif run:
            bursts.append(run)
            run = 0
    assert np.mean(bursts) == pytest.approx(1 / r, rel=0.1)
    assert np.mean(lost) == pytest.approx(p / (p + r), rel=0.1)


def test_gilbert_elliott_partial_loss_in_states() -> None:
    s = LinkSettings(ge_p=0.1, ge_r=0.1, ge_bad=0.5, ge_good=0.02)
    lost = np.mean([not times for _, times, _, _ in _run(s, n=50_000)])
    assert lost == pytest.approx(0.5 * 0.5 + 0.5 * 0.02, rel=0.1)


@pytest.mark.parametrize("dist", ["uniform", "normal"])
def test_delay_mean_and_spread(dist: str) -> None:
    s = LinkSettings(delay=0.1, jitter=0.01, jitter_dist=dist)
    delays = np.array([times[0] - t for t, times, _, _ in _run(s)])
    assert delays.mean() == pytest.approx(0.1, abs=5e-4)
    expected_sd = 0.01 / np.sqrt(3) if dist == "uniform" else 0.01
    assert delays.std() == pytest.approx(expected_sd, rel=0.05)
    if dist == "uniform":
        assert delays.min() >= 0.09 and delays.max() <= 0.11


def test_constant_delay() -> None:
    delays = {round(times[0] - t, 12) for t, times, _, _ in _run(LinkSettings(delay=0.05))}
    assert delays == {0.05}


def test_duplicate_rate() -> None:
    res = _run(LinkSettings(duplicate=0.05))
    dup = sum(d for _, _, d, _ in res)
    assert dup / N == pytest.approx(0.05, abs=0.006)
    assert all(len(times) == (2 if d else 1) for _, times, d, _ in res)


def test_reorder_rate_netem_semantics() -> None:
    res = _run(LinkSettings(delay=0.1, reorder=0.25))
    skipped = [t for t, times, _, r in res if r]
    assert len(skipped) / N == pytest.approx(0.25, abs=0.015)
    # A reordered message skips the delay and so overtakes earlier delayed ones.
    assert all(times[0] == t for t, times, _, r in res if r)
    assert all(times[0] == pytest.approx(t + 0.1) for t, times, _, r in res if not r)


def test_rate_limit_serialises_and_queues() -> None:
    # 1000 B/s, 100-byte messages every 10 ms: 0.1 s each, so the queue grows.
    res = _run(LinkSettings(rate=1000), n=5, size=100)
    exits = [times[0] for _, times, _, _ in res]
    assert exits == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])
    spaced = _run(LinkSettings(rate="8kbit"), n=3, gap=1.0, size=100)
    assert [times[0] - t for t, times, _, _ in spaced] == pytest.approx([0.1] * 3)


def test_down_drops_everything() -> None:
    assert all(not times for _, times, _, _ in _run(LinkSettings(down=True), n=100))


def test_same_seed_same_decisions_and_links_independent() -> None:
    s = LinkSettings(delay=0.05, jitter=0.02, loss=0.1, duplicate=0.1, reorder=0.1)
    assert _run(s, n=2000, seed=5) == _run(s, n=2000, seed=5)
    assert _run(s, n=2000, seed=5) != _run(s, n=2000, seed=6)
    a, b = link_rng(5, 1, 2).random(4), link_rng(5, 2, 1).random(4)
    assert not np.array_equal(a, b)


def test_changing_one_impairment_does_not_shift_others() -> None:
    base = _run(LinkSettings(delay=0.1, jitter=0.01), n=500)
    lossy = _run(LinkSettings(delay=0.1, jitter=0.01, loss=0.3), n=500)
    for (_, t1, _, _), (_, t2, _, _) in zip(base, lossy, strict=True):
        if t2:
            assert t1 == t2
