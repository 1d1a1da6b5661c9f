"""Example 1 (Fig 3): its deterministic trajectories, those of the measurement-noise
variant in the authors' code (not in the paper; docs/experiments.md), the closed-loop
step's conventions, and the figure command.

The w = 2 limits are rational: the period-3 cycle of trajectory a is
x = (309, -45, -457)/49 = (6.3061, -0.9184, -9.3265) and trajectory b's fixed
point is x = -13/9 = -1.4444 with xhat = -25/9 = -2.7778. After the 24 updates of
Fig 3 both are within 1e-3 of them.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from youla_ref import loop
from youla_ref.systems import example1

REPO = Path(__file__).resolve().parents[2]
CYCLE_A = np.array([6.306, -0.918, -9.327])  # w = 2, trajectory a (3 decimals)
FIXED_B = (-1.444, -2.778)                  # w = 2, trajectory b: (x, xhat) (3 decimals)


def _matches_some_rotation(values: np.ndarray, cycle: np.ndarray, atol: float) -> bool:
    return any(np.allclose(values, np.roll(cycle, k), atol=atol, rtol=0)
               for k in range(len(cycle)))


def test_shapes_are_time_first_with_batch_last():
    tr = example1.simulate(2.0)
    assert tr.x.shape == (25, 1, 2) and tr.xhat.shape == (25, 1, 2)
    assert tr.u.shape == (24, 1, 2) and tr.y.shape == (24, 1, 2)
    assert tr.state_T.s2.shape == (0, 2) and tr.state_T.q.shape == (0, 2)
    np.testing.assert_array_equal(tr.x[0, 0], [-1.0, 0.0])   # ICs a, b
    np.testing.assert_array_equal(tr.xhat[0, 0], [0.0, -1.0])


def test_w0_first_values_exact_and_convergence_to_zero():
    tr = example1.simulate(0.0)
    a, b = tr.x[:, 0, 0], tr.x[:, 0, 1]
    np.testing.assert_array_equal(a[:3], [-1.0, 0.5, 0.25])
    np.testing.assert_array_equal(b[:4], [0.0, -2.5, 1.25, 0.625])
    assert np.max(np.abs(tr.x[-1])) < 1e-5
    assert np.max(np.abs(tr.xhat[-1])) < 1e-5


def test_w2_trajectory_a_period3_cycle():
    x_a = example1.simulate(2.0).x[:, 0, 0]
    last = x_a[-3:]
    assert _matches_some_rotation(last, CYCLE_A, atol=1e-3), last
    # Exactly periodic in the limit: a longer run repeats with period 3 to 1e-9.
    long_a = example1.simulate(2.0, n_samples=400).x[:, 0, 0]
    np.testing.assert_allclose(long_a[-3:], long_a[-6:-3], atol=1e-9, rtol=0)
    assert _matches_some_rotation(long_a[-3:], np.array([309, -45, -457]) / 49, atol=1e-9)


def test_w2_trajectory_b_fixed_point():
    tr = example1.simulate(2.0)
    x_b, xhat_b = tr.x[:, 0, 1], tr.xhat[:, 0, 1]
    assert abs(x_b[-1] - FIXED_B[0]) < 1e-3
    assert abs(xhat_b[-1] - FIXED_B[1]) < 1e-3
    # Not contracting: a and b stay apart under the same disturbance.
    assert np.max(np.abs(tr.x[-3:, 0, 0] - tr.x[-3:, 0, 1])) > 1.0


def test_step_uses_old_values_on_both_lines():
    # One step by hand (Example 1, eqs. (21)-(23)): u = Q(x - xhat), x+ = 0.5|x| + u + w,
    # xhat+ = 0.5|xhat| + u, all from the step-t values.
    rng = np.random.default_rng(0)
    x, xhat, w = rng.normal(size=(3, 1, 7)) * 3
    empty = np.zeros((0, 7))
    state = loop.LoopState(x=x, xhat=xhat, s2=empty, q=empty, s1=empty)
    nxt, sig, _ = loop.step(example1.task(), loop.Policy("youla"),
                                   example1.youla_map(), state, w, np.zeros_like(w))
    u = np.minimum(2.5 - 5 * (x - xhat), 0)
    np.testing.assert_allclose(sig.u, u, rtol=0, atol=1e-15)
    np.testing.assert_allclose(nxt.x, 0.5 * np.abs(x) + u + w, rtol=0, atol=1e-15)
    np.testing.assert_allclose(nxt.xhat, 0.5 * np.abs(xhat) + u, rtol=0, atol=1e-15)


def test_measurement_noise_variant():
    # The authors' measurement-noise variant (docs/experiments.md): v = 0 converges to 0;
    # v = 1 oscillates between -1.2 and 0.6, a and b out of phase.
    quiet = example1.simulate_noisy(0.0)
    assert np.max(np.abs(quiet.x[-1])) < 1e-5
    x = example1.simulate_noisy(1.0).x[:, 0, :]  # (25, 2)
    for last_two in (x[-2:, 0], x[-2:, 1]):
        assert np.allclose(sorted(last_two), [-1.2, 0.6], atol=1e-3, rtol=0)
    assert abs(x[-1, 0] - x[-1, 1]) > 1.7  # out of phase: one low, one high


# ------------------------------------------------------------------ figure and CLI

def test_figure_renders_and_replots_from_cache(tmp_path):
    from paper_figures import fig03_example1

    cache = tmp_path / "cache"
    written = fig03_example1.run("quick", tmp_path, cache=cache)
    by_suffix = {p.suffix: p for p in written}
    assert set(by_suffix) == {".npz", ".pdf", ".png"}
    assert by_suffix[".npz"].parent == cache / "figures"     # computed data: the cache
    for path in written:
        assert path.stat().st_size > 0
    assert by_suffix[".pdf"].parent == by_suffix[".png"].parent == tmp_path
    assert by_suffix[".png"].stat().st_size < 300_000

    # --plot-only reads the cache: a doctored cache must change the picture.
    with np.load(by_suffix[".npz"]) as data:
        cached = {k: data[k] for k in data.files}
    np.testing.assert_array_equal(cached["x"][0, :, 1], example1.simulate(2.0).x[:, 0, 1])
    png_before = by_suffix[".png"].read_bytes()
    cached["x"] = np.zeros_like(cached["x"])
    np.savez(by_suffix[".npz"], **cached)
    replotted = fig03_example1.run("quick", tmp_path, plot_only=True, cache=cache)
    assert [p.suffix for p in replotted] == [".pdf", ".png"]
    assert replotted[1].read_bytes() != png_before


def test_plot_only_without_cache_fails_clearly(tmp_path):
    from paper_figures import fig03_example1
    from paper_figures.common import MissingResults
    with pytest.raises(MissingResults, match="make them with `python -m paper_figures fig3`"):
        fig03_example1.run("quick", tmp_path, plot_only=True, cache=tmp_path / "empty")


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "paper_figures", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, "MPLBACKEND": "Agg"})


def test_cli_unknown_name_exits_2_and_lists_known(tmp_path):
    result = _cli("fig3", "fig99", "--out", str(tmp_path / "out"))
    assert result.returncode == 2
    assert not (tmp_path / "out").exists()  # nothing is made before names are checked
    assert "fig99" in result.stderr and "fig3" in result.stderr


def test_cli_makes_fig03_alias(tmp_path):
    cache = str(tmp_path / "cache")
    result = _cli("fig03", "--scale", "quick", "--out", str(tmp_path), "--cache", cache)
    assert result.returncode == 0, result.stderr
    assert "[fig3]" in result.stdout and "done in" in result.stdout
    assert (tmp_path / "fig03_example1.pdf").stat().st_size > 0
    result = _cli("fig3", "--plot-only", "--out", str(tmp_path), "--cache", cache)
    assert result.returncode == 0, result.stderr


def test_cli_plot_only_without_results_is_one_line_naming_the_command(tmp_path):
    result = _cli("fig10", "--plot-only", "--out", str(tmp_path), "--cache", str(tmp_path / "c"))
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert "python -m paper_figures fig10 --scale quick" in lines[0]


def test_cli_defaults_to_the_quick_scale_and_help_warns_of_paper_time():
    result = _cli("--help")
    assert result.returncode == 0
    text = " ".join(result.stdout.split())
    assert "(default: quick)" in text and "--scale paper trains as in the paper" in text
    assert "8 h" in text


def test_cartpole_runs_cli_documents_every_option():
    from paper_figures import cartpole_runs
    parser = cartpole_runs.command_line()
    assert [a.dest for a in parser._actions if not a.help] == []
    assert parser.get_default("scale") == "quick"       # paper training only on request


def test_cache_folder_order(monkeypatch, tmp_path):
    from paper_figures.common import cache_dir
    monkeypatch.delenv("YOULA_REF_CACHE", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    assert cache_dir() == Path.home() / ".cache" / "youla-ref"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "youla-ref"
    monkeypatch.setenv("YOULA_REF_CACHE", str(tmp_path / "mine"))
    assert cache_dir() == tmp_path / "mine"
    assert cache_dir(tmp_path / "given") == tmp_path / "given"
    assert REPO not in cache_dir().parents
