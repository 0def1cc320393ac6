"""``ablations report`` where data is missing: what a sweep lacks is named on the page and the rest still
renders (a sweep of few stages, one without runs, maps runs that predate their artifact); an unknown
sweep exits 2 naming the sweeps there are. The sweeps are logged by ``tests.report_rigs``.
"""

from __future__ import annotations

import re
import uuid

from ablations.cli import main
from ablations.track import Tracker
from rates.intervals import wilson_interval

from dashboards.browser import check_page
from tests.report_rigs import TITLES, log_sweep, run_report, write_study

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


def test_missing_metrics_are_named_and_the_rest_still_renders(mlflow_server, tmp_path, capsys):
    name, study = write_study(tmp_path, PARTIAL)
    log_sweep(mlflow_server, study, artifacts=None, student_entropy=False)
    code, page, err = run_report(mlflow_server, name, tmp_path, capsys)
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
    code, page, err = run_report(mlflow_server, name, tmp_path, capsys)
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


def test_maps_runs_that_predate_the_artifact_are_named(mlflow_server, tmp_path, capsys):
    name, study = write_study(tmp_path, MAPS_WITHOUT_ARTIFACT)
    log_sweep(mlflow_server, study, artifacts=None)
    code, page, err = run_report(mlflow_server, name, tmp_path, capsys)
    assert code == 0 and page is not None, err
    text = check_page(page).text
    found = re.search(
        r"Not drawn: no affordance maps logged \(run (\w+) of stage maps has no "
        r"affordance_maps/maps.npz: it predates that artifact\)",
        text,
    )
    assert found, text
