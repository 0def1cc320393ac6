"""``ablations report`` on a sweep with every stage: an HTML page that a real headless Chromium renders
with every figure and table (the numbers pooled from metrics of known values, ``tests.report_rigs``), a
figure that does not decode named by the page, and the maps drawn with ``grasping`` unimportable.

The affordance maps are real: the ``affordance_maps`` step run on a real dataset (pybullet scenes) and two
untrained smoke-scale networks, its artifact logged to the maps trials. The report draws them from that
artifact alone: it runs with ``grasping`` made unimportable. Missing data and unknown sweeps:
``tests/test_report_gaps.py``.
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
from pathlib import Path

import pytest
from ablations.cli import main
from ablations.plan import build_plan
from ablations.spec import load_study
from mlflow import MlflowClient
from rates.intervals import mcnemar_exact_p, paired_interval, paired_mdd, wilson_interval

from dashboards.browser import check_page
from tests.report_rigs import PAIRED, TITLES, log_sweep, write_study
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


@pytest.fixture(scope="module")
def full_report(mlflow_server, artifacts, tmp_path_factory) -> tuple[str, Path, str, str]:
    """(parent run id, page, stdout, stderr) of ``ablations report`` on a sweep with every stage."""
    tmp = tmp_path_factory.mktemp("full-report")
    name, study = write_study(tmp, FULL)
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
