"""`exoassist tune` in-process: a small, short search writes a config that loads."""

from __future__ import annotations

import tomllib

from app.cli import main
from controller.config import Params, apply_patch, load_params
from controller.tuning import SEARCH_SPACE, default_suite, evaluate, search, search_normalised

ROBUST = ["--set", "oscillator.variant=robust"]  # the batch search: paper and robust gains


def _robust() -> Params:
    return apply_patch(Params(), {"oscillator": {"variant": "robust"}})


def test_quick_tune_writes_a_loadable_config_not_worse_than_the_start(tmp_path, capsys):
    out = tmp_path / "tuned.toml"
    argv = ["tune", "--quick", "--duration", "6", "--candidates", "6", "--generations", "2",
            "--seed", "3", "--out", str(out), *ROBUST]  # fmt: skip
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
    start, tuned = evaluate([_robust(), apply_patch(_robust(), data)], suite)
    assert tuned.score <= start.score


def test_tune_rejects_unknown_parameters(tmp_path):
    argv = ["tune", "--quick", "--only", "k_phi,warp", "--out", str(tmp_path / "x.toml")]
    assert main(argv) == 2
    assert not (tmp_path / "x.toml").exists()


def test_score_prefers_the_tuned_kind_of_candidate():
    # a candidate that never learns (zero gains) must score far worse than the default
    suite = default_suite(6.0, seed=1, quick=True)
    frozen = apply_patch(_robust(), {"oscillator": {"k_phi": 0.0, "k_omega": 0.0,
                                                     "k_alpha": 0.0}})  # fmt: skip
    good, bad = evaluate([_robust(), frozen], suite)
    assert bad.onset_worst == 10.0  # never switches on: counted as ONSET_MISS
    assert bad.score > good.score + 5.0


def test_parallel_search_gives_the_serial_results():
    suite = default_suite(3.0, seed=5, quick=True)
    kw = dict(candidates=5, generations=2, seed=7, suite=suite, chunk=400, progress=lambda m: None)
    seen: list[int] = []
    serial = search(_robust(), jobs=1, **kw)
    parallel = search(_robust(), jobs=2, on_samples=seen.append, **kw)
    assert [r.values for r in serial] == [r.values for r in parallel]
    assert [r.figures.as_dict() for r in serial] == [r.figures.as_dict() for r in parallel]
    # the workers' progress reaches the caller: every batch's samples (2 batches x 2 gens)
    assert sum(seen) == 2 * 2 * (3000 // 1000) * 1000


def test_tune_jobs_on_the_command_line(tmp_path, capsys):
    out = tmp_path / "t.toml"
    argv = ["tune", "--quick", "--duration", "3", "--candidates", "4", "--generations", "1",
            "--jobs", "2", "--seed", "1", "--out", str(out), *ROBUST]  # fmt: skip
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "lower is better" in text and "better:" in text
    assert load_params(out).oscillator.k_phi > 0
    assert main(["tune", "--jobs", "0", "--out", str(tmp_path / "x.toml")]) == 2


def test_normalised_search_is_the_same_in_parallel_and_writes_a_config(tmp_path, capsys):
    start = apply_patch(Params(), {"oscillator": {"variant": "normalised"}})
    fams = ["steady"]
    serial = search_normalised(start, 3, 4, fams, jobs=1)
    parallel = search_normalised(start, 3, 4, fams, jobs=2)
    assert [r.total for r in serial] == [r.total for r in parallel]
    assert [r.params for r in serial] == [r.params for r in parallel]
    out = tmp_path / "n.toml"
    argv = ["tune", "--quick", "--candidates", "2", "--jobs", "2", "--out", str(out),
            "--set", "oscillator.variant=normalised"]  # fmt: skip
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "lower is better" in text and "written" in text
    data = tomllib.loads(out.read_text())
    assert set(data) == {"oscillator"} and set(data["oscillator"]) == {
        "variant",
        "lock_strides",
        "shape_strides",
        "periodicity_max",
        "amplitude_min",
        "meas_noise",
    }
    loaded = load_params(out)
    assert loaded.oscillator.lock_strides == data["oscillator"]["lock_strides"]
    assert loaded.oscillator.variant == "normalised"  # the file selects what it tuned
