"""The sweeps the report tests read: a study file's plan logged as a finished sweep to a real MLflow server
by the platform's own tracker (``log_sweep``), with metrics of known values so the pooled numbers can be
checked, and ``ablations report`` run on it (``run_report``).
"""

from __future__ import annotations

import json
import re
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from ablations.cli import main
from ablations.plan import build_plan
from ablations.spec import load_study
from ablations.track import FINISHED, Tracker, TrialRecord, log_metrics
from rates.intervals import mcnemar_exact_p, paired_interval, paired_mdd, wilson_interval

# the figures of a full report, in the order the page shows them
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


def write_study(tmp_path: Path, template: str) -> tuple[str, Path]:
    """A study file of ``template`` under a fresh sweep name: (name, path)."""
    name = f"report-{uuid.uuid4().hex[:8]}"
    path = tmp_path / f"{name}.yaml"
    path.write_text(template.format(name=name))
    return name, path


def run_report(uri: str, name: str, out: Path, capsys) -> tuple[int, Path | None, str]:
    """``ablations report NAME``: (exit code, the page it wrote or None, stderr)."""
    code = main(["report", name, "--tracking-uri", uri, "--out", str(out)])
    captured = capsys.readouterr()
    found = re.search(r"^report: (.+\.html)$", captured.out, re.M)
    return code, Path(found.group(1)) if found else None, captured.err
