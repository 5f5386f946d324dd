"""`exoassist tune` in-process: a small, short search writes a config that loads."""

from __future__ import annotations

import tomllib

from app.cli import main
from controller.config import Params, apply_patch, load_params
from controller.tuning import SEARCH_SPACE, default_suite, evaluate


def test_quick_tune_writes_a_loadable_config_not_worse_than_the_start(tmp_path, capsys):
    out = tmp_path / "tuned.toml"
    argv = ["tune", "--quick", "--duration", "6", "--candidates", "6", "--generations", "2",
            "--seed", "3", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert "generation 2/2" in captured.err  # progress, one line per generation
    assert "written" in captured.out

    data = tomllib.loads(out.read_text())
    assert set(data) <= {"oscillator", "assistance"}  # only the sections it tunes
    tuned_keys = {key for sec, key, *_ in SEARCH_SPACE.values()}
    assert {k for body in data.values() for k in body} <= tuned_keys
    loaded = load_params(out)  # validates as a whole config (other keys: defaults)
    assert loaded.oscillator.k_phi == data["oscillator"]["k_phi"]

    suite = default_suite(6.0, seed=3, quick=True)
    start, tuned = evaluate([Params(), apply_patch(Params(), data)], suite)
    assert tuned.score <= start.score


def test_tune_rejects_unknown_parameters(tmp_path):
    argv = ["tune", "--quick", "--only", "k_phi,warp", "--out", str(tmp_path / "x.toml")]
    assert main(argv) == 2
    assert not (tmp_path / "x.toml").exists()


def test_score_prefers_the_tuned_kind_of_candidate():
    # a candidate that never learns (zero gains) must score far worse than the default
    suite = default_suite(6.0, seed=1, quick=True)
    frozen = apply_patch(Params(), {"oscillator": {"k_phi": 0.0, "k_omega": 0.0,
                                                   "k_alpha": 0.0}})  # fmt: skip
    good, bad = evaluate([Params(), frozen], suite)
    assert bad.onset_worst == 10.0  # never switches on: counted as ONSET_MISS
    assert bad.score > good.score + 5.0
