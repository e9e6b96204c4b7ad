import itertools
import math
from statistics import NormalDist

import numpy as np
import pytest
from teleop.shared.core.impairments import (
    DuplicateConfig,
    Impairment,
    ImpairmentConfig,
    JitterConfig,
    LossConfig,
    load_trace,
)

TS = 0.05


def cfg(**d) -> ImpairmentConfig:
    return ImpairmentConfig.from_dict(d)


def run(imp: Impairment, n: int, transit: float = 0.0) -> list[list[float]]:
    """Samples sent every TS, reaching the channel `transit` seconds later, in order."""
    return [imp.process(i, i * TS, i * TS + transit) for i in range(n)]


def delays_of(imp: Impairment, n: int) -> np.ndarray:
    out = run(imp, n)
    return np.array([r[0] - i * TS for i, r in enumerate(out)])


def check_identity(imp: Impairment) -> None:
    st = imp.stats()
    assert st["received"] == st["forwarded"] - st["duplicated"] + st["dropped_loss"] + st["dropped_outage"]


def ecdf_at(x: np.ndarray, q: float) -> float:
    return float(np.mean(x <= q))


# DKW inequality: P(sup |F_n - F| > eps) <= 2 exp(-2 n eps^2); n=50_000, eps=0.01 -> < 1e-4.
N_DIST = 50_000
DKW_EPS = 0.01


# --- reproducibility --------------------------------------------------------------------------------

FULL = {
    "delay_s": 0.2,
    "jitter": {"kind": "pareto", "scale_s": 0.01, "shape": 2.5},
    "loss": {"kind": "gilbert_elliott", "p_gb": 0.02, "p_bg": 0.3},
    "duplicate": {"p": 0.05, "extra_delay_s": 0.003},
}


def test_same_seed_same_output_different_seed_differs():
    a = run(Impairment(cfg(**FULL), seed=11), 3000)
    b = run(Impairment(cfg(**FULL), seed=11), 3000)
    c = run(Impairment(cfg(**FULL), seed=12), 3000)
    assert a == b
    assert a != c


def test_streams_are_independent_enabling_loss_keeps_delays():
    base = {"delay_s": 0.1, "jitter": {"kind": "normal", "sigma_s": 0.01}}
    plain = run(Impairment(cfg(**base), seed=5), 2000)
    lossy = run(Impairment(cfg(**base, loss={"kind": "bernoulli", "p": 0.3}), seed=5), 2000)
    assert any(not r for r in lossy)
    assert all(r == p for r, p in zip(lossy, plain, strict=True) if r)


def test_perfect_link_by_default():
    imp = Impairment(ImpairmentConfig(), seed=0)
    assert imp.process(3, 1.0, 1.0) == [1.0]
    assert imp.process(4, 1.05, 1.2) == [1.2]  # zero delay requested, transport already spent
    assert imp.stats()["clamped"] == 1


# --- loss ------------------------------------------------------------------------------------------------


def test_bernoulli_loss_rate():
    n, p = 100_000, 0.1
    imp = Impairment(cfg(loss={"kind": "bernoulli", "p": p}), seed=1)
    run(imp, n)
    rate = imp.stats()["dropped_loss"] / n
    # Binomial: sd = sqrt(p(1-p)/n) = 9.5e-4; bound 5 sd.
    assert abs(rate - p) < 5 * math.sqrt(p * (1 - p) / n)
    check_identity(imp)


def test_gilbert_elliott_rate_and_burst_length():
    n, p_gb, p_bg = 200_000, 0.01, 0.25
    imp = Impairment(cfg(loss={"kind": "gilbert_elliott", "p_gb": p_gb, "p_bg": p_bg}), seed=2)
    lost = np.array([not r for r in run(imp, n)])
    pi_bad = p_gb / (p_gb + p_bg)  # stationary loss rate with loss_good=0, loss_bad=1: 0.0385
    # Markov chain: var of the mean ~ pi(1-pi)(1+lam)/(1-lam)/n, lam = 1 - p_gb - p_bg (= 0.74),
    # sd ~ 1.1e-3; bound 5 sd.
    lam = 1 - p_gb - p_bg
    sd_rate = math.sqrt(pi_bad * (1 - pi_bad) * (1 + lam) / (1 - lam) / n)
    assert abs(lost.mean() - pi_bad) < 5 * sd_rate
    # Burst lengths are geometric with mean 1/p_bg = 4, sd sqrt(1-p_bg)/p_bg = 3.46;
    # about n*pi/4 = 1900 bursts, so the sd of the mean is ~0.08; bound 5 sd.
    edges = np.diff(np.concatenate([[0], lost.astype(int), [0]]))
    bursts = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    sd_mean = math.sqrt(1 - p_bg) / p_bg / math.sqrt(len(bursts))
    assert abs(bursts.mean() - 1 / p_bg) < 5 * sd_mean
    assert len(bursts) > 1000


def test_gilbert_elliott_partial_loss_in_each_state():
    n = 200_000
    c = {"kind": "gilbert_elliott", "p_gb": 0.05, "p_bg": 0.05, "loss_good": 0.02, "loss_bad": 0.5}
    imp = Impairment(cfg(loss=c), seed=3)
    run(imp, n)
    expected = 0.5 * 0.02 + 0.5 * 0.5  # symmetric chain: half the time in each state
    lam = 1 - 0.05 - 0.05
    # sd of the mean: state-occupancy part (Markov-inflated, scaled by the loss gap 0.48) plus the
    # per-sample Bernoulli part, added (a conservative bound on the combined sd); bound 5 sd.
    sd = math.sqrt(0.25 * (1 + lam) / (1 - lam) / n) * 0.48 + math.sqrt(0.25 / n)
    assert abs(imp.stats()["dropped_loss"] / n - expected) < 5 * sd


# --- jitter distributions --------------------------------------------------------------------------


def test_uniform_jitter():
    base, hw = 0.05, 0.01
    d = delays_of(Impairment(cfg(delay_s=base, jitter={"kind": "uniform", "half_width_s": hw}), seed=4), N_DIST)
    assert d.min() >= base - hw and d.max() <= base + hw
    assert abs(d.mean() - base) < 5 * (hw / math.sqrt(3)) / math.sqrt(N_DIST)
    for q in (0.1, 0.5, 0.9):
        assert abs(ecdf_at(d, base + hw * (2 * q - 1)) - q) < DKW_EPS


def test_normal_jitter():
    base, sigma = 0.1, 0.02  # truncation at 0 is 5 sigma away: negligible
    d = delays_of(Impairment(cfg(delay_s=base, jitter={"kind": "normal", "sigma_s": sigma}), seed=5), N_DIST)
    assert abs(d.mean() - base) < 5 * sigma / math.sqrt(N_DIST)
    assert abs(d.std() - sigma) < 0.02 * sigma
    dist = NormalDist(base, sigma)
    for q in (0.05, 0.25, 0.5, 0.75, 0.95):
        assert abs(ecdf_at(d, dist.inv_cdf(q)) - q) < DKW_EPS


def test_normal_jitter_truncated_at_zero():
    sigma = 0.01  # delay_s = 0: half-normal
    d = delays_of(Impairment(cfg(jitter={"kind": "normal", "sigma_s": sigma}), seed=6), N_DIST)
    assert d.min() >= 0.0
    half_normal_mean = sigma * math.sqrt(2 / math.pi)
    half_normal_sd = sigma * math.sqrt(1 - 2 / math.pi)
    assert abs(d.mean() - half_normal_mean) < 5 * half_normal_sd / math.sqrt(N_DIST)
    for x in (0.005, 0.01, 0.02):
        assert abs(ecdf_at(d, x) - (2 * NormalDist(0, sigma).cdf(x) - 1)) < DKW_EPS


def test_pareto_jitter():
    base, scale, shape = 0.05, 0.01, 3.0
    c = cfg(delay_s=base, jitter={"kind": "pareto", "scale_s": scale, "shape": shape})
    d = delays_of(Impairment(c, seed=7), N_DIST)
    assert d.min() >= base  # added on top
    mean = base + scale / (shape - 1)
    sd = scale * math.sqrt(shape / ((shape - 1) ** 2 * (shape - 2)))
    assert abs(d.mean() - mean) < 5 * sd / math.sqrt(N_DIST)
    for q in (0.25, 0.5, 0.9, 0.99):
        x = base + scale * ((1 - q) ** (-1 / shape) - 1)
        assert abs(ecdf_at(d, x) - q) < DKW_EPS


# --- delay semantics ----------------------------------------------------------------------------


def test_delay_from_t_send_not_arrival_and_clamp():
    imp = Impairment(cfg(delay_s=0.5), seed=0)
    assert imp.process(0, 10.0, 10.2) == [pytest.approx(10.5)]  # 0.2 s of transport is part of 0.5
    assert imp.process(1, 10.0, 10.7) == [10.7]  # already past: forward at arrival
    st = imp.stats()
    assert st["clamped"] == 1 and st["delay"]["max"] == pytest.approx(0.7)


def test_clock_offset_shifts_release():
    imp = Impairment(cfg(delay_s=0.5), seed=0)
    imp.set_clock_offset(100.0)  # channel clock = sender clock + 100
    assert imp.process(0, 10.0, 110.1) == [pytest.approx(110.5)]
    with pytest.raises(ValueError):
        imp.set_clock_offset(math.inf)


def test_duplicates():
    imp = Impairment(cfg(delay_s=0.1, duplicate={"p": 1.0, "extra_delay_s": 0.004}), seed=0)
    assert imp.process(0, 1.0, 1.0) == [pytest.approx(1.1), pytest.approx(1.104)]
    imp2 = Impairment(cfg(duplicate={"p": 0.2}), seed=9)
    run(imp2, 20_000)
    st = imp2.stats()
    assert abs(st["duplicated"] / 20_000 - 0.2) < 5 * math.sqrt(0.16 / 20_000)
    check_identity(imp2)


def test_outages_relative_to_start_time():
    imp = Impairment(cfg(delay_s=0.1, outages=[[1.0, 2.0], [5.0, 5.5]]), seed=0, t0=100.0)
    sent = [100.0 + i * TS for i in range(200)]
    out = [imp.process(i, t, t) for i, t in enumerate(sent)]
    dropped = [t - 100.0 for t, r in zip(sent, out, strict=True) if not r]
    expected = [t - 100.0 for t in sent if 1.0 <= t - 100.0 < 2.0 or 5.0 <= t - 100.0 < 5.5]
    assert dropped == pytest.approx(expected)
    assert imp.stats()["dropped_outage"] == len(expected) == 30
    imp.set_start_time(0.0)
    assert imp.process(500, 101.5, 101.5) != []  # 101.5 s after the new origin: no window


def test_reorder_count_matches_brute_force():
    c = cfg(delay_s=0.1, jitter={"kind": "uniform", "half_width_s": 0.08})
    imp = Impairment(c, seed=8)
    out = run(imp, 5000, transit=0.001)
    first = [r[0] for r in out]
    brute = sum(any(first[j] > first[i] for j in range(max(0, i - 10), i)) for i in range(len(first)))
    assert imp.stats()["reordered"] == brute > 100


def test_no_reorder_gives_non_decreasing_release_times():
    c = cfg(
        delay_s=0.1,
        jitter={"kind": "pareto", "scale_s": 0.05, "shape": 1.5},
        duplicate={"p": 0.1, "extra_delay_s": 0.02},
        loss={"kind": "bernoulli", "p": 0.1},
        reorder=False,
    )
    imp = Impairment(c, seed=10)
    times = [t for r in run(imp, 5000) for t in r]
    assert all(b >= a for a, b in itertools.pairwise(times))
    assert imp.stats()["reordered"] == 0
    check_identity(imp)
    # The same seed with reordering allowed does reorder.
    imp2 = Impairment(cfg(**{**c.to_dict(), "reorder": True}), seed=10)
    run(imp2, 5000)
    assert imp2.stats()["reordered"] > 0


def test_counter_identity_full_model():
    imp = Impairment(cfg(**FULL, outages=[[10.0, 20.0]]), seed=13)
    run(imp, 10_000)
    st = imp.stats()
    assert min(st["dropped_loss"], st["dropped_outage"], st["duplicated"], st["reordered"]) > 0
    check_identity(imp)


def test_process_rejects_non_finite():
    imp = Impairment(ImpairmentConfig(), seed=0)
    with pytest.raises(ValueError):
        imp.process(0, math.nan, 1.0)


@pytest.mark.parametrize("seed", [-1, 1.5, None, True])
def test_bad_seed(seed):
    with pytest.raises(ValueError, match="seed"):
        Impairment(ImpairmentConfig(), seed=seed)


# --- trace file --------------------------------------------------------------------------------------


def test_trace_one_per_line_cycled(tmp_path):
    p = tmp_path / "d.txt"
    p.write_text("# measured\n0.10\n0.20\n\n0.30\n")
    imp = Impairment(cfg(trace_file=str(p)), seed=0)
    out = [imp.process(s, 0.0, 0.0)[0] for s in range(7)]
    assert out == pytest.approx([0.1, 0.2, 0.3, 0.1, 0.2, 0.3, 0.1])


def test_trace_csv_with_seq_and_header(tmp_path):
    p = tmp_path / "d.csv"
    p.write_text("seq,delay_s\n5,0.5\n6,0.6\n7,0.7\n")
    tr = load_trace(p)
    assert tr.first_seq == 5 and [tr.delay(s) for s in (5, 6, 7, 8, 4)] == [0.5, 0.6, 0.7, 0.5, 0.7]
    p2 = tmp_path / "h.csv"
    p2.write_text("delay_s\n0.25\n")
    assert load_trace(p2).delay(99) == 0.25


def test_trace_relative_path_resolved_against_base_dir(tmp_path):
    (tmp_path / "d.txt").write_text("0.4\n")
    c = ImpairmentConfig.from_dict({"trace_file": "d.txt"}, base_dir=tmp_path)
    assert c.trace_file == str(tmp_path / "d.txt")
    assert Impairment(c, seed=0).process(0, 1.0, 1.0) == [pytest.approx(1.4)]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "no delays"),
        ("# only comments\n", "no delays"),
        ("seq,delay_s\n", "no delays|header but no delays"),
        ("0.1\nabc\n", "line 2"),
        ("0.1\n-0.2\n", ">= 0"),
        ("0.1\nnan\n", "finite"),
        ("seq,delay_s\n1,0.1\n3,0.1\n", "does not follow"),
        ("seq,delay_s\n1,0.1,7\n", "seq,delay_s"),
        ("time,delay\n1,0.1\n", "header"),
        ("0.1,0.2\n", "one delay"),
    ],
)
def test_trace_errors(tmp_path, text, match):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(ValueError, match=match):
        cfg(trace_file=str(p))


def test_trace_missing_file(tmp_path):
    with pytest.raises(ValueError, match="cannot be read"):
        cfg(trace_file=str(tmp_path / "nope.csv"))


# --- configuration ---------------------------------------------------------------------------------


def test_round_trip_to_dict():
    c = cfg(**FULL, reorder=False, outages=[[1, 2]])
    assert ImpairmentConfig.from_dict(c.to_dict()) == c
    assert ImpairmentConfig.from_dict(None) == ImpairmentConfig() == cfg()
    assert cfg(jitter="none").jitter == JitterConfig()


def test_direct_construction_validates():
    assert ImpairmentConfig(delay_s=0.1, loss=LossConfig("bernoulli", p=0.1)).loss.p == 0.1
    with pytest.raises(ValueError, match="duplicate.p"):
        DuplicateConfig(p=2.0)
    with pytest.raises(ValueError, match="jitter.sigma_s"):
        JitterConfig("uniform", half_width_s=0.01, sigma_s=0.1)


@pytest.mark.parametrize(
    ("d", "match"),
    [
        ({"delay": 0.1}, r"'delay' is not a known key; allowed here: delay_s"),
        ({"jitter": {"kind": "uniform", "half_width_s": 0.0, "hw": 1}}, r"'jitter.hw' is not a known key"),
        ({"jitter": {"kind": "gauss"}}, r"'jitter.kind' is 'gauss'; use one of none, uniform"),
        ({"jitter": {"sigma_s": 0.1}}, r"'jitter.kind' is None"),
        ({"jitter": 0.1}, r"'jitter' is 0.1; give a table"),
        ({"jitter": {"kind": "uniform"}}, r"'jitter.half_width_s' is missing.*add half_width_s"),
        ({"jitter": {"kind": "pareto", "scale_s": 0.01}}, r"'jitter.shape' is missing"),
        ({"jitter": {"kind": "normal", "half_width_s": 0.1}}, r"'jitter.half_width_s' is not a known key"),
        ({"jitter": {"kind": "pareto", "scale_s": 0.0, "shape": 2}}, r"'jitter.scale_s'.*> 0"),
        ({"delay_s": 0.005, "jitter": {"kind": "uniform", "half_width_s": 0.01}}, r"half_width_s <= delay_s"),
        ({"jitter": {"kind": "normal", "sigma_s": -1}}, r"'jitter.sigma_s' is -1.0; it must be >= 0"),
        ({"delay_s": -0.1}, r"'delay_s' is -0.1; it must be >= 0"),
        ({"delay_s": "0.1"}, r"'delay_s' is '0.1'; give a number"),
        ({"delay_s": True}, r"'delay_s' is True; give a number"),
        ({"delay_s": math.nan}, r"'delay_s' is nan; give a finite number"),
        ({"loss": {"kind": "bernoulli", "p": 1.5}}, r"'loss.p' is 1.5; it must be <= 1"),
        ({"loss": {"kind": "bernoulli"}}, r"'loss.p' is missing"),
        ({"loss": {"kind": "bernoulli", "p": 0.1, "p_gb": 0.1}}, r"'loss.p_gb' is not a known key"),
        ({"loss": {"kind": "gilbert_elliott", "p_gb": 0.1}}, r"'loss.p_bg' is missing"),
        ({"loss": {"kind": "gilbert_elliott", "p_gb": 0.1, "p_bg": 0.2, "loss_bad": -0.1}}, r"'loss.loss_bad'"),
        ({"loss": {"kind": "random"}}, r"'loss.kind' is 'random'; use one of none, bernoulli, gilbert_elliott"),
        ({"duplicate": {"p": 0.1, "delay": 0.1}}, r"'duplicate.delay' is not a known key"),
        ({"duplicate": 0.1}, r"'duplicate' is 0.1"),
        ({"duplicate": {"extra_delay_s": -1}}, r"'duplicate.extra_delay_s'"),
        ({"reorder": "no"}, r"'reorder' is 'no'; use true or false"),
        ({"outages": [[2.0, 1.0]]}, r"'outages\[0\]\[1\]' is 1.0; it must be > 2.0"),
        ({"outages": [[1.0]]}, r"'outages\[0\]' is \[1.0\]; give \[start, end\]"),
        ({"outages": [[-1.0, 1.0]]}, r"'outages\[0\]\[0\]' is -1.0"),
        ({"outages": "1-2"}, r"'outages' is '1-2'; give a list"),
        ({"trace_file": 3}, r"'trace_file' is 3; give a file path"),
        ({"trace_file": "x.csv", "delay_s": 0.1}, r"'trace_file' replaces delay_s and jitter"),
    ],
)
def test_config_errors(d, match):
    with pytest.raises(ValueError, match=match):
        ImpairmentConfig.from_dict(d)


def test_config_top_level_not_a_mapping():
    with pytest.raises(ValueError, match="give a table"):
        ImpairmentConfig.from_dict([1, 2])  # type: ignore[arg-type]
