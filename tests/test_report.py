"""``ablations report``: sweeps logged to a real MLflow server -> an HTML page that a real headless
Chromium renders with every figure; missing data is named on the page; unknown sweeps exit 2.

The sweeps are laid out by the platform's own planner (``build_plan``) and logged by its own tracker
(parent run, child runs, tags, ``result.json``, ``trials.json``) with metrics of known values, so the
pooled numbers can be checked; the affordance maps are real: the ``affordance_maps`` step run on a
real dataset (pybullet scenes) and two untrained smoke-scale networks, its artifact logged to the maps
trials. The report draws them from that artifact alone: it runs with ``grasping`` made unimportable.
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import re
import subprocess
import sys
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from ablations.cli import main
from ablations.plan import build_plan
from ablations.spec import load_study
from ablations.track import FINISHED, Tracker, TrialRecord, log_metrics
from mlflow import MlflowClient
from rates.intervals import mcnemar_exact_p, paired_interval, paired_mdd, wilson_interval

from dashboards.browser import check_page
from tests.test_affordance_maps import make_maps_inputs, run_maps_step

FULL = """\
name: {name}
scale: smoke
stages:
  data: {{step: "grasping.studies:collect_sim_dataset", params: {{n_human: 4, n_robot: 2}}}}
  proxy: {{step: "grasping.studies:train_affordance", needs: [data]}}
  teacher: {{step: "grasping.studies:train_teacher", needs: [data, proxy], grid: {{label_fraction: [0.1, 1.0]}}}}
  pseudo_labels:
    step: grasping.studies:pseudo_label
    needs: [data, teacher]
    grid: {{angles_sampled: [4, 16], top_n: [1, 2]}}
  student: {{step: "grasping.studies:train_student", needs: [data, proxy, teacher, pseudo_labels]}}
  maps: {{step: "grasping.studies:affordance_maps", needs: [data, teacher, student]}}
  evaluate:
    step: grasping.studies:evaluate_in_sim
    needs: [teacher, student, proxy]
    params: {{picks: 40, score_with_proxy: true}}
  bank: {{step: "grasping.studies:bank_states", params: {{n_states: 40}}}}
  paired:
    step: grasping.studies:evaluate_in_sim
    needs: [teacher, student, bank]
    params: {{mode: bank}}
"""
# Two seeds; no evaluation, one angles_sampled value, no top_n, students without entropy, no models.
PARTIAL = """\
name: {name}
scale: smoke
seeds: [0, 1]
stages:
  data: {{step: "grasping.studies:collect_sim_dataset"}}
  proxy: {{step: "grasping.studies:train_affordance", needs: [data]}}
  teacher: {{step: "grasping.studies:train_teacher", needs: [data, proxy], grid: {{label_fraction: [0.25, 1.0]}}}}
  pseudo_labels: {{step: "grasping.studies:pseudo_label", needs: [data, teacher], params: {{angles_sampled: 16}}}}
  student: {{step: "grasping.studies:train_student", needs: [data, proxy, teacher, pseudo_labels]}}
"""
# A study whose maps trials finished but logged no maps: runs from before the step logged its artifact.
MAPS_WITHOUT_ARTIFACT = """\
name: {name}
scale: smoke
stages:
  data: {{step: "grasping.studies:collect_sim_dataset"}}
  proxy: {{step: "grasping.studies:train_affordance", needs: [data]}}
  teacher: {{step: "grasping.studies:train_teacher", needs: [data, proxy], grid: {{label_fraction: [0.5]}}}}
  pseudo_labels: {{step: "grasping.studies:pseudo_label", needs: [data, teacher]}}
  student: {{step: "grasping.studies:train_student", needs: [data, proxy, teacher, pseudo_labels]}}
  maps: {{step: "grasping.studies:affordance_maps", needs: [data, teacher, student]}}
"""
# `ablations report` in a process where grasping cannot be imported; it says what heavy modules it loaded.
WITHOUT_GRASPING = """\
import sys


class NoGrasping:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] == "grasping":
            raise ImportError(f"{name}: grasping is unimportable in this process")


sys.meta_path.insert(0, NoGrasping())
from ablations.cli import main

code = main(sys.argv[1:])
print("imported:", sorted(m for m in ("grasping", "torch", "pybullet") if m in sys.modules))
sys.exit(code)
"""
TITLES = [
    "Proxy success vs label fraction",
    "Proxy success vs angles sampled",
    "Proxy success vs labels per scene (top-n)",
    "Simulated evaluation: teacher vs student",
    "Paired differences on banked bin states",
    "Proxy agreement with simulated outcomes",
    "Entropy of teacher and student maps",
    "Affordance maps: teacher vs student on the same scenes",
]


# the paired table of every bank evaluation: both succeed, only the student, only the teacher, neither
PAIRED = (20, 8, 3, 9)

# metric prefix -> (balanced accuracy, picks called right, mean probability, picks)
PROXY_VERDICTS = {"teacher_": (0.70, 30, 0.60, 40), "student_": (0.72, 32, 0.65, 40), "": (0.71, 62, 0.625, 80)}


def teacher_successes(label_fraction: float, seed: int) -> int:
    return int(6 + 8 * label_fraction) + seed  # of 20 validation scenes


def student_successes(labels: dict) -> int:
    bonus = (2 if labels.get("angles_sampled", 16) == 16 else 0) - (labels.get("top_n", 1) - 1)
    return teacher_successes(labels["label_fraction"], labels["seed"]) + 1 + bonus


def _grasp_metrics(successes: int, *, entropy: float | None) -> dict[str, float]:
    low, high = wilson_interval(successes, 20)
    out = {
        "proxy_success_rate": successes / 20,
        "proxy_successes": successes,
        "n_scenes": 20,
        "proxy_success_ci_low": low,
        "proxy_success_ci_high": high,
        "proxy_success_rate_ema": successes / 20 - 0.05,
    }
    return out | ({"entropy": entropy} if entropy is not None else {})


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory) -> dict[str, Path]:
    """A real dataset of pybullet picks, two real (untrained) smoke-scale grasp networks, and the maps
    the ``affordance_maps`` step makes of them."""
    root = tmp_path_factory.mktemp("report-artifacts")
    inputs = make_maps_inputs(root)
    ctx, result = run_maps_step(root, inputs)
    (root / "maps-result.json").write_text(json.dumps(result))
    return {
        **inputs,
        "maps": ctx.artifact_root / "affordance_maps" / "maps.npz",
        "maps_result": root / "maps-result.json",
    }


def log_sweep(uri: str, study_file: Path, *, artifacts: dict[str, Path] | None, student_entropy: bool = True) -> str:
    """Log the study's plan as a finished sweep, as ``run_sweep`` would; returns the parent run id."""
    plan = build_plan(load_study(study_file))
    tracker = Tracker(uri)
    exp = tracker.experiment_id(plan.study.name) or ""
    parent, _ = tracker.open_parent(
        experiment_id=exp, sweep=plan.study.name, spec_hash=plan.spec_hash, tags={"ablations.scale": plan.scale}
    )
    records: dict[str, TrialRecord] = {}

    def log_trial(trial) -> TrialRecord:  # noqa: ANN001
        rec = TrialRecord(key=trial.key, stage=trial.stage, name=trial.name, labels=dict(trial.labels))
        ups = {s: records[k].run_id or "" for s, k in trial.upstream.items()}
        rec.run_id = tracker.create_trial_run(
            experiment_id=exp,
            parent_id=parent,
            record=rec,
            params=trial.logged_params,
            tags={},
            upstream=dict(trial.upstream),
            upstream_runs=ups,
        )
        labels, metrics, result = trial.labels, {}, {}
        if trial.stage == "teacher":
            metrics = _grasp_metrics(
                teacher_successes(labels["label_fraction"], labels["seed"]), entropy=6.0 - labels["label_fraction"]
            )
        elif trial.stage == "student":
            metrics = _grasp_metrics(student_successes(labels), entropy=2.0 if student_entropy else None)
            if student_entropy:  # judged the paper's way too: at its teacher's angles, one success fewer
                metrics |= {
                    f"teacher_angle_{k}": v
                    for k, v in _grasp_metrics(student_successes(labels) - 1, entropy=None).items()
                }
        elif trial.stage == "proxy":
            result = {"balanced_accuracy": 0.8, "accuracy": 0.75, "n_val": 20}
        elif trial.stage == "evaluate":
            for name, k in (("teacher", 20 + labels["seed"]), ("student", 30 + labels["seed"])):
                low, high = wilson_interval(k, 40)
                metrics |= {f"{name}_success_rate": k / 40, f"{name}_ci_low": low, f"{name}_ci_high": high}
                result |= {f"{name}_success_rate": k / 40, f"{name}_attempts": 40}
            # the proxy's verdicts on those picks: right on 30 (teacher) and 32 (student) of 40
            for prefix, (bal, correct, prob, n) in PROXY_VERDICTS.items():
                metrics |= {
                    f"{prefix}proxy_balanced_accuracy": bal,
                    f"{prefix}proxy_accuracy": correct / n,
                    f"{prefix}proxy_mean_prob": prob,
                    f"{prefix}proxy_picks": n,
                }
        elif trial.stage == "paired":
            both, only_student, only_teacher, neither = PAIRED
            n = sum(PAIRED)
            for name, k in (("teacher", both + only_teacher), ("student", both + only_student)):
                low, high = wilson_interval(k, n)
                metrics |= {f"{name}_success_rate": k / n, f"{name}_ci_low": low, f"{name}_ci_high": high}
                result |= {f"{name}_success_rate": k / n, f"{name}_attempts": n}
            low, high = paired_interval(*PAIRED)
            metrics |= {
                f"paired/student vs teacher/{k}": v
                for k, v in {
                    "n": n,
                    "diff": (only_student - only_teacher) / n,
                    "ci_low": low,
                    "ci_high": high,
                    "boot_ci_low": low - 0.01,
                    "boot_ci_high": high + 0.01,
                    "mcnemar_p": mcnemar_exact_p(8, 3),
                    "only_first": only_student,
                    "only_second": only_teacher,
                    "mdd80": paired_mdd(n, 11 / n),
                    "proxy_human_last": 0.05,
                    "proxy_teacher_last": 0.075,
                }.items()
            }
        # the step's own time, as workers log it: 60 s per trial of the stage's position in the plan
        metrics["step_seconds"] = 60.0 * (1 + plan.study.topological().index(trial.stage))
        log_metrics(tracker.client, rec.run_id, metrics)
        if artifacts and trial.stage == "data":
            tracker.client.log_artifact(rec.run_id, str(artifacts["dataset"]))
            tracker.client.log_artifact(rec.run_id, str(artifacts["splits"]))
        if artifacts and trial.stage in ("teacher", "student") and labels["seed"] == 0:
            tracker.client.log_artifact(rec.run_id, str(artifacts[trial.stage]), "model")
        if trial.stage == "maps":  # the role the step declares; the artifact where the step made one
            result = json.loads(artifacts["maps_result"].read_text()) if artifacts else {"role": "affordance_maps"}
            if artifacts:
                tracker.client.log_artifact(rec.run_id, str(artifacts["maps"]), "affordance_maps")
        tracker.finish_trial(
            rec.run_id, result=result or {k: v for k, v in metrics.items() if k == "proxy_success_rate"}
        )
        rec.status = FINISHED
        return rec

    # Stage by stage (upstream runs first), the trials of a stage in parallel: a sweep of 56 trials
    # logged one call at a time takes most of a minute on a busy machine.
    with ThreadPoolExecutor(max_workers=8) as pool:
        for stage in plan.study.topological():
            for rec in pool.map(log_trial, plan.of_stage(stage)):
                records[rec.key] = rec
    tracker.close_parent(parent, status="FINISHED", records=records.values())
    return parent


def _study(tmp_path: Path, template: str) -> tuple[str, Path]:
    name = f"report-{uuid.uuid4().hex[:8]}"
    path = tmp_path / f"{name}.yaml"
    path.write_text(template.format(name=name))
    return name, path


def _report(uri: str, name: str, out: Path, capsys) -> tuple[int, Path | None, str]:
    code = main(["report", name, "--tracking-uri", uri, "--out", str(out)])
    captured = capsys.readouterr()
    found = re.search(r"^report: (.+\.html)$", captured.out, re.M)
    return code, Path(found.group(1)) if found else None, captured.err


@pytest.fixture(scope="module")
def full_report(mlflow_server, artifacts, tmp_path_factory) -> tuple[str, Path, str, str]:
    """(parent run id, page, stdout, stderr) of ``ablations report`` on a sweep with every stage."""
    tmp = tmp_path_factory.mktemp("full-report")
    name, study = _study(tmp, FULL)
    parent = log_sweep(mlflow_server, study, artifacts=artifacts)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(
            ["report", name, "--tracking-uri", mlflow_server, "--out", str(tmp / "out"), "--figures", str(tmp / "png")]
        )
    assert code == 0, err.getvalue()
    found = re.search(r"^report: (.+\.html)$", out.getvalue(), re.M)
    assert found, out.getvalue()
    return parent, Path(found.group(1)), out.getvalue(), err.getvalue()


def test_full_sweep_report_renders_every_figure_in_chromium(full_report, mlflow_server):
    parent, page, out, err = full_report
    assert page.is_file() and "warning" not in err
    for title in TITLES:
        assert title in out  # the command's table of what it drew
    shown = check_page(page)
    assert (shown.total, shown.loaded, shown.failed) == (8, 8, []), shown.text
    assert shown.titles == TITLES
    assert "Not drawn" not in shown.text
    low, high = wilson_interval(6, 20)
    assert f"teacher 0.1 0.300 {low:.3f}-{high:.3f} 6 / 20 1 0.250" in shown.text
    assert "student [angles_sampled=16, top_n=1] 1 0.850" in shown.text  # 14 + 1 + 2 of 20
    assert "student at the teacher's angles [angles_sampled=16, top_n=1] 1 0.800" in shown.text  # one fewer
    assert "teacher evaluate: label_fraction=1, angles_sampled=16, top_n=2 0.500" in shown.text  # 20 of 40 picks
    # the paired differences: student - teacher = (8 - 3) / 40 on every bank evaluation, with its numbers
    low, high = paired_interval(*PAIRED)
    assert (
        f"label_fraction=0.1, angles_sampled=4, top_n=1 student - teacher 40 +12.5 "
        f"[{100 * low:+.1f}, {100 * high:+.1f}]"
    ) in shown.text
    verdict = (
        "first higher" if low > 0 else f"not resolved (|difference| < {100 * paired_mdd(40, 11 / 40):.1f} pts unseen)"
    )
    assert f"{mcnemar_exact_p(8, 3):.3g} 8 / 3 {100 * paired_mdd(40, 11 / 40):.1f} {verdict} +5.0 +7.5" in shown.text, (
        shown.text
    )  # the verdict, then the proxy's differences in both protocols (last epoch)
    assert "proxy, teacher's angle (paper), last epoch" in shown.text and "proxy, human angle, EMA" not in shown.text
    assert "Paired differences on banked bin states: numbers" in out  # the verdict table, in the terminal too
    setting = "[label_fraction=1, angles_sampled=16, top_n=2]"
    low, high = wilson_interval(62, 80)
    assert (
        f"all picks {setting} 0.710 0.775 [{low:.3f}, {high:.3f}] 0.625" in shown.text
    )  # teacher 20 + student 30 of 80
    low, high = wilson_interval(50, 80)
    assert f"0.625 [{low:.3f}, {high:.3f}] 80 1" in shown.text
    low, high = wilson_interval(15, 20)
    assert f"validation picks 0.800 0.750 [{low:.3f}, {high:.3f}]" in shown.text
    assert "8 of 8 figures loaded" in shown.text
    # compute by stage: each stage's trials times the minutes log_sweep gave them
    plan = build_plan(load_study(next(Path(page).parents[1].glob("report-*.yaml"))))
    minutes = 0
    for i, stage in enumerate(plan.study.topological(), start=1):
        n = len(plan.of_stage(stage))
        minutes += n * i
        assert f"{stage} {n} {n} {float(n * i):.1f} {float(i):.1f}" in shown.text, stage
    assert f"all stages {len(plan)} {len(plan)} {float(minutes):.1f}" in shown.text
    # --figures: the same figures as PNG files, named after the sweep and the figure
    files = sorted(re.findall(r"^figure: (.+\.png)$", out, re.M))
    assert len(files) == 8 and all(Path(f).read_bytes().startswith(b"\x89PNG") for f in files)
    assert any(f.endswith("-proxy_agreement_with_simulated_outcomes.png") for f in files)
    logged = [a.path for a in MlflowClient(mlflow_server).list_artifacts(parent, "report")]
    assert logged == [f"report/{page.name}"]


def test_a_figure_that_does_not_decode_is_reported_by_the_page(full_report, tmp_path):
    html = full_report[1].read_text()
    first = re.search(r'src="data:image/png;base64,([^"]+)"', html)
    broken = base64.b64encode(b"\x89PNG not an image").decode()
    page = tmp_path / "broken.html"
    page.write_text(html.replace(first.group(1), broken, 1))
    shown = check_page(page)
    assert shown.total == 8 and shown.loaded == 7 and shown.failed == [TITLES[0]]
    assert "7 of 8 figures loaded (not loaded: Proxy success vs label fraction)" in shown.text


def test_missing_metrics_are_named_and_the_rest_still_renders(mlflow_server, tmp_path, capsys):
    name, study = _study(tmp_path, PARTIAL)
    log_sweep(mlflow_server, study, artifacts=None, student_entropy=False)
    code, page, err = _report(mlflow_server, name, tmp_path, capsys)
    assert code == 0 and page is not None, err
    shown = check_page(page)
    assert (shown.total, shown.loaded, shown.titles) == (1, 1, [TITLES[0]])
    text = shown.text
    # seeds pooled by counts: teacher at label fraction 0.25 is 8 + 9 of 40, with the Wilson interval of that
    low, high = wilson_interval(17, 40)
    assert f"teacher 0.25 0.425 {low:.3f}-{high:.3f} 17 / 40 2 0.375" in text
    assert "Not drawn: angles_sampled takes one value in this sweep (16)" in text
    assert "Not drawn: no teacher or student run has parameter top_n" in text
    assert "Not drawn: no finished runs of a simulated evaluation stage" in text
    assert "Not drawn: no finished simulated evaluation scored its picks with the proxy" in text
    assert "Not drawn: no finished simulated evaluation in bank mode" in text
    assert "Not drawn: no finished runs of stage student with metric entropy" in text
    assert (
        "Not drawn: no affordance maps logged (the sweep has no finished stage of step "
        "grasping.studies:affordance_maps, as sweeps that predate it have none)"
    ) in text
    assert "stage teacher (teacher)" in text and "stage student (student)" in text


def test_a_sweep_without_runs_renders_a_page_that_says_so(mlflow_server, tmp_path, capsys):
    tracker = Tracker(mlflow_server)
    name = f"empty-{uuid.uuid4().hex[:8]}"
    exp = tracker.experiment_id(name) or ""
    parent, _ = tracker.open_parent(experiment_id=exp, sweep=name, spec_hash="0" * 16, tags={})
    code, page, err = _report(mlflow_server, name, tmp_path, capsys)
    assert code == 0 and page is not None
    assert f"warning: sweep {name!r} has no trial runs (parent run {parent})" in err
    shown = check_page(page)
    assert (shown.total, shown.loaded) == (0, 0)
    assert "has no trial runs" in shown.text and "No trials." in shown.text
    assert "Not drawn: no finished runs of stage teacher/student with metric proxy_success_rate" in shown.text


def test_unknown_sweep_exits_2_with_the_names_there_are(mlflow_server, tmp_path, capsys):
    tracker = Tracker(mlflow_server)
    known = f"known-{uuid.uuid4().hex[:8]}"
    tracker.open_parent(experiment_id=tracker.experiment_id(known) or "", sweep=known, spec_hash="1" * 16, tags={})
    assert main(["report", "no-such-sweep", "--tracking-uri", mlflow_server, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no sweep named 'no-such-sweep'" in err and known in err
    assert not list(tmp_path.iterdir())


def test_the_report_draws_the_logged_maps_with_grasping_unimportable(full_report, mlflow_server, tmp_path):
    """The maps come from the maps step's artifact alone: no model runs, nothing of grasping (or torch,
    or pybullet) is imported, and the figure is the same one the in-process report drew."""
    sweep = full_report[1].stem
    done = subprocess.run(
        [
            sys.executable,
            "-c",
            WITHOUT_GRASPING,
            "report",
            sweep,
            "--tracking-uri",
            mlflow_server,
            "--out",
            str(tmp_path),
            "--no-log",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "COLUMNS": "200"},
    )
    assert done.returncode == 0, done.stderr
    assert "imported: []" in done.stdout, done.stdout
    shown = check_page(tmp_path / f"{sweep}.html")
    assert shown.titles == TITLES and shown.loaded == shown.total == 8 and "Not drawn" not in shown.text
    assert "Softmax3D over 16 angles" in shown.text and "validation scenes of data[seed=0]" in shown.text


def test_maps_runs_that_predate_the_artifact_are_named(mlflow_server, tmp_path, capsys):
    name, study = _study(tmp_path, MAPS_WITHOUT_ARTIFACT)
    log_sweep(mlflow_server, study, artifacts=None)
    code, page, err = _report(mlflow_server, name, tmp_path, capsys)
    assert code == 0 and page is not None, err
    text = check_page(page).text
    found = re.search(
        r"Not drawn: no affordance maps logged \(run (\w+) of stage maps has no "
        r"affordance_maps/maps.npz: it predates that artifact\)",
        text,
    )
    assert found, text
