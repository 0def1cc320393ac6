"""Study-file validation: every bad input is one line naming file, line and field; nothing starts."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest
from ablations.cli import main
from ablations.spec import SpecError, load_study

GOOD = """\
name: spec-good
description: fine
scale: cpu
seeds: [0, 1]
stages:
  data:
    step: tests.toy_steps:make_data
    params: {n: 3}
    resources: {cpus: 1, custom: {robot_cell: 1}}
  train:
    step: tests.toy_steps:train
    needs: [data]
    grid: {lr: [0.1, 1]}
    retries: 1
    retry_exceptions: [ValueError, json.JSONDecodeError]
    max_concurrent: 2
"""


def write(tmp_path: Path, text: str, name: str = "study.yaml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def test_good_study_loads_with_defaults(tmp_path: Path) -> None:
    study = load_study(write(tmp_path, GOOD))
    assert study.name == "spec-good" and study.scale == "cpu" and study.seeds == (0, 1)
    assert list(study.stages) == ["data", "train"]
    train = study.stages["train"]
    assert train.grid == {"lr": (0.1, 1)} and train.needs == ("data",)
    assert train.retries == 1 and train.retry_exceptions == ("ValueError", "json.JSONDecodeError")
    assert study.stages["data"].resources.custom == {"robot_cell": 1}
    assert study.stages["data"].resources.gpus == 0
    assert study.summary == ("train",)  # default: the stages nothing depends on
    assert study.downstream("data") == {"data", "train"}


# (description, text, field path in the message, line, words that must be in the message)
BAD = [
    (
        "unknown stage in needs",
        GOOD.replace("needs: [data]", "needs: [dta]"),
        "stages.train.needs[0]",
        12,
        ["unknown stage 'dta'", "data, train"],
    ),
    (
        "cycle",
        GOOD.replace("    params: {n: 3}", "    needs: [train]\n    params: {n: 3}"),
        "stages.data.needs",
        8,
        ["cycle", "data -> train -> data"],
    ),
    (
        "unimportable module",
        GOOD.replace("tests.toy_steps:train", "toy_stepz:train"),
        "stages.train.step",
        11,
        ["cannot import", "ModuleNotFoundError"],
    ),
    (
        "missing function",
        GOOD.replace("tests.toy_steps:train", "tests.toy_steps:trane"),
        "stages.train.step",
        11,
        ["no attribute 'trane'"],
    ),
    (
        "not callable",
        GOOD.replace("tests.toy_steps:train", "tests.toy_steps:NOT_CALLABLE"),
        "stages.train.step",
        11,
        ["not a function"],
    ),
    (
        "grid value of the wrong type",
        GOOD.replace("grid: {lr: [0.1, 1]}", "grid: {lr: [0.1, fast]}"),
        "stages.train.grid.lr[1]",
        13,
        ["'fast'", "lr: float", "valid number"],
    ),
    (
        "param of the wrong type",
        GOOD.replace("params: {n: 3}", "params: {n: 3.5}"),
        "stages.data.params.n",
        8,
        ["3.5", "n: int"],
    ),
    (
        "unknown param",
        GOOD.replace("params: {n: 3}", "params: {n: 3, size: 2}"),
        "stages.data.params.size",
        8,
        ["no parameter 'size'", "n, offset, salt"],
    ),
    (
        "missing required param",
        GOOD.replace("    grid: {lr: [0.1, 1]}\n", ""),
        "stages.train",
        10,
        ["requires parameter 'lr'"],
    ),
    (
        "missing required field",
        GOOD.replace("    step: tests.toy_steps:make_data\n", ""),
        "stages.data.step",
        6,
        ["required field 'step' is missing"],
    ),
    ("missing stages", "name: x\n", "stages", 1, ["required field 'stages' is missing"]),
    (
        "unknown stage key",
        GOOD.replace("    max_concurrent: 2", "    max_concurency: 2"),
        "stages.train.max_concurency",
        16,
        ["unknown key 'max_concurency'", "max_concurrent"],
    ),
    ("unknown top-level key", GOOD + "sumary: [train]\n", "sumary", 17, ["unknown key 'sumary'", "summary"]),
    ("unknown scale", GOOD.replace("scale: cpu", "scale: huge"), "scale", 3, ["'huge'", "smoke, cpu, paper"]),
    (
        "negative retries",
        GOOD.replace("retries: 1", "retries: -1"),
        "stages.train.retries",
        14,
        ["greater than or equal to 0"],
    ),
    (
        "unknown exception name",
        GOOD.replace("[ValueError, json.JSONDecodeError]", "[ValueEror]"),
        "stages.train.retry_exceptions[0]",
        15,
        ["not an exception class"],
    ),
    (
        "reserved param",
        GOOD.replace("params: {n: 3}", "params: {n: 3, seed: 4}"),
        "stages.data.params.seed",
        8,
        ["reserved", "ctx.seed"],
    ),
    (
        "grid entry not a list",
        GOOD.replace("grid: {lr: [0.1, 1]}", "grid: {lr: 0.1}"),
        "stages.train.grid.lr",
        13,
        ["valid list"],
    ),
    ("unknown summary stage", GOOD + "summary: [evaluate]\n", "summary[0]", 17, ["unknown stage 'evaluate'"]),
    (
        "duplicate key",
        GOOD.replace("    params: {n: 3}\n", "    params: {n: 3}\n    params: {n: 4}\n"),
        "stages.data.params",
        9,
        ["duplicate key"],
    ),
    (
        "exclude names no grid parameter",
        GOOD.replace("max_concurrent: 2", "max_concurrent: 2\n    exclude: [{lr: 1}, {rate: 1}]"),
        "stages.train.exclude[1].rate",
        17,
        ["'rate' is not a grid parameter", "allowed: lr, seed"],
    ),
    (
        "exclude value not in the grid",
        GOOD.replace("max_concurrent: 2", "max_concurrent: 2\n    exclude: [{lr: 0.5}]"),
        "stages.train.exclude[0].lr",
        17,
        ["0.5 is not among the grid values of 'lr'"],
    ),
    (
        "exclude everything",
        GOOD.replace("max_concurrent: 2", "max_concurrent: 2\n    exclude: [{}]"),
        "stages.train.exclude[0]",
        17,
        ["empty mapping"],
    ),
    (
        "step taking seed",
        GOOD.replace("tests.toy_steps:train", "tests.toy_steps:wants_seed").replace("    grid: {lr: [0.1, 1]}\n", ""),
        "stages.train.step",
        11,
        ["ctx.seed"],
    ),
    (
        "step whose first parameter is not ctx",
        GOOD.replace("tests.toy_steps:train", "tests.toy_steps:announce"),
        "stages.train.step",
        11,
        ["its first parameter is 'path'", "step(ctx, ...)"],
    ),
    (
        "step from a module outside the project",
        GOOD.replace("tests.toy_steps:train", "os:system"),
        "stages.train.step",
        11,
        ["module 'os' is not this project's", "step_modules"],
    ),
    (
        "step_modules entry not a module name",
        GOOD + "step_modules: [my-lab]\n",
        "step_modules[0]",
        17,
        ["'my-lab' is not a module name"],
    ),
    ("max_trials below 1", GOOD + "max_trials: 0\n", "max_trials", 17, ["greater than or equal to 1"]),
]


@pytest.mark.parametrize(("text", "field", "line", "words"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_study_names_file_line_field(tmp_path: Path, text: str, field: str, line: int, words: list[str]) -> None:
    path = write(tmp_path, text)
    with pytest.raises(SpecError) as info:
        load_study(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}:{line}: {field}: "), message
    for word in words:
        assert word in message, message


def test_type_hints_literal_path_optional_and_kwargs(tmp_path: Path) -> None:
    ok = """\
    name: typed
    stages:
      a:
        step: tests.toy_steps:typed
        params: {rate: 1, count: 2, mode: b, path: /tmp/x}
      b:
        step: tests.toy_steps:open_kwargs
        params: {anything: [1, 2], goes: {x: 1}}
    """
    study = load_study(write(tmp_path, ok))
    assert study.stages["a"].params["rate"] == 1  # float accepts an int
    bad_literal = ok.replace("mode: b", "mode: c")
    with pytest.raises(SpecError, match=r"stages\.a\.params\.mode: 'c' does not fit mode: .*'a' or 'b'"):
        load_study(write(tmp_path, bad_literal))
    bad_int = ok.replace("count: 2", "count: '2'")
    with pytest.raises(SpecError, match=r"stages\.a\.params\.count: '2' does not fit count: int"):
        load_study(write(tmp_path, bad_int))


def test_constraints_in_the_signature_are_checked_at_load(tmp_path: Path) -> None:
    text = "name: bounded\nstages:\n  a:\n    step: tests.toy_steps:bounded\n    grid: {fraction: [0.5, 1]}\n"
    assert load_study(write(tmp_path, text)).stages["a"].grid["fraction"] == (0.5, 1)
    for old, new, where, allowed in (
        ("[0.5, 1]", "[0.5, 0]", "stages.a.grid.fraction[1]", "float > 0 and <= 1"),
        ("[0.5, 1]", "[1.01]", "stages.a.grid.fraction[0]", "float > 0 and <= 1"),
        ("grid: {fraction: [0.5, 1]}", "params: {fraction: 1, n: 0}", "stages.a.params.n", "int >= 1"),
    ):
        path = write(tmp_path, text.replace(old, new))
        with pytest.raises(SpecError) as info:
            load_study(path)
        assert str(info.value).startswith(f"{path}:5: {where}: "), info.value
        name = where.split(".")[3].split("[")[0]
        assert f"does not fit {name}: {allowed} of tests.toy_steps:bounded" in str(info.value)


def test_needs_map_stages_to_the_inputs_a_step_declares(tmp_path: Path) -> None:
    text = (
        "name: inputs\nstages:\n  samples:\n    step: tests.toy_steps:make_data\n    params: {n: 3}\n"
        "  fit:\n    step: tests.toy_steps:learn\n    params: {lr: 0.1}\n    needs: {data: samples}\n"
    )
    study = load_study(write(tmp_path, text))
    assert study.stages["fit"].needs == ("samples",) and study.stages["fit"].input_map == {"data": "samples"}
    assert study.stages["fit"].input_name("samples") == "data"
    for needs, where, words in (
        ("{dat: samples}", "stages.fit.needs.dat", "has no input 'dat'; its inputs: data (optional: prior)"),
        ("[samples]", "stages.fit.needs[0]", "has no input 'samples'"),
        ("{data: sample}", "stages.fit.needs.data", "unknown stage 'sample'"),
        ("{prior: samples}", "stages.fit.needs", "reads input 'data': give the stage"),
    ):
        path = write(tmp_path, text.replace("{data: samples}", needs))
        with pytest.raises(SpecError) as info:
            load_study(path)
        assert str(info.value).startswith(f"{path}:9: {where}: "), info.value
        assert words in str(info.value), info.value


def test_unreadable_and_invalid_yaml(tmp_path: Path) -> None:
    with pytest.raises(SpecError, match="cannot read study file"):
        load_study(tmp_path / "missing.yaml")
    with pytest.raises(SpecError, match=r"study\.yaml:2: not valid YAML"):
        load_study(write(tmp_path, "name: x\nstages: a: b\n"))
    with pytest.raises(SpecError, match="a study file is a mapping"):
        load_study(write(tmp_path, "- just\n- a list\n"))


def test_cli_exits_2_and_starts_nothing(
    tmp_path: Path, mlflow_server: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import ablations.server
    import ray
    from mlflow import MlflowClient

    started: list[str] = []
    monkeypatch.setattr(ray, "init", lambda *a, **k: started.append("ray.init"))
    monkeypatch.setattr(ablations.server, "start_server", lambda *a, **k: started.append("mlflow server"))
    client = MlflowClient(mlflow_server)
    before = [(e.experiment_id, len(client.search_runs([e.experiment_id]))) for e in client.search_experiments()]

    bad = write(tmp_path, GOOD.replace("grid: {lr: [0.1, 1]}", "grid: {lr: [0.1, fast]}"))
    runs = tmp_path / "runs"
    assert main(["sweep", str(bad), "--runs-dir", str(runs)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{bad}:13: stages.train.grid.lr[1]" in err

    # Without a tracking URI the embedded server would start: it must not, and no runs dir appears.
    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    assert main(["sweep", str(bad), "--runs-dir", str(runs)]) == 2
    good = write(tmp_path, GOOD, "good.yaml")
    assert main(["sweep", str(good), "--runs-dir", str(runs), "--scale", "huge"]) == 2
    assert "--scale: scale 'huge' is unknown; allowed: smoke, cpu, paper" in capsys.readouterr().err
    assert main(["sweep", str(good), "--runs-dir", str(runs), "--force", "nope"]) == 2
    assert "--force 'nope': no such stage" in capsys.readouterr().err

    assert started == []
    assert not runs.exists()
    after = [(e.experiment_id, len(client.search_runs([e.experiment_id]))) for e in client.search_experiments()]
    assert sorted(after) == sorted(before)


def test_the_scales_are_the_step_modules(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from ablations.plan import build_plan

    lab, free = f"lab_{tmp_path.name}", f"free_{tmp_path.name}"
    (tmp_path / f"{lab}.py").write_text('SCALES = ("tiny", "huge")\n\ndef fit(ctx, salt=""):\n    return {}\n')
    (tmp_path / f"{free}.py").write_text('def fit(ctx, salt=""):\n    return {}\n')
    monkeypatch.syspath_prepend(str(tmp_path))
    head = f"name: s\nstep_modules: [{lab}, {free}]\n"
    study = load_study(write(tmp_path, head + f"stages:\n  a: {{step: '{lab}:fit'}}\n  b: {{step: '{free}:fit'}}\n"))
    assert study.scales == ("tiny", "huge") and study.scale == "tiny"  # the first is the default
    assert build_plan(study, scale="huge").scale == "huge"
    with pytest.raises(ValueError, match="scale 'smoke' is unknown; allowed: tiny, huge"):
        build_plan(study, scale="smoke")
    wrong = write(tmp_path, head + f"scale: cpu\nstages:\n  a: {{step: '{lab}:fit'}}\n")
    with pytest.raises(SpecError, match=rf"^{wrong}:3: scale: 'cpu' is not a scale; allowed: tiny, huge$"):
        load_study(wrong)
    # a module that declares none runs at any scale; with no declarer the study names its own
    alone = head + f"stages:\n  b: {{step: '{free}:fit'}}\n"
    with pytest.raises(SpecError, match="scale: required field 'scale' is missing: no step module"):
        load_study(write(tmp_path, alone))
    assert load_study(write(tmp_path, "scale: anything\n" + alone)).scale == "anything"
    # modules that share no scale
    mixed = head + f"stages:\n  a: {{step: '{lab}:fit'}}\n  c: {{step: 'tests.toy_steps:summarize'}}\n"
    no_common = rf"stages: its step modules \({lab}, tests.toy_steps\) declare no scale in common"
    with pytest.raises(SpecError, match=no_common):
        load_study(write(tmp_path, mixed))
