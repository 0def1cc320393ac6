"""Pair the picks of evaluations that judged on the same bank, across studies: replicate against
replicate of one arm (how far two trainings of the same recipe land apart), and a difference pooled
over replicates (student - teacher at a fraction, averaged over the replicates, each state weighing
once). Reads each study's judged run's ``outcomes.parquet`` (every pick) from a runs dir or a server.

A bank's states are the same in every evaluation of the same bank trial, and a model's pick on a state
is a pure function of both, so two evaluations pair state by state as if they were one.

    python experiments/pair_across.py --runs-dir DIR \\
        --arm r0=label_fraction_decisive --arm r1=label_fraction_replicates \\
        --pair "student:label_fraction:0.05" "teacher:label_fraction:0.05" ...

Model names are the evaluation's (``stage:grid:value...``); a replicate's ``:replicate:N`` suffix is
dropped, so the same name finds an arm in each study. Where one arm's study calls the same recipe by
another name (a variant's ``student_4:label_fraction:0.1:epochs:4`` is the ``student:label_fraction:0.1``
of a study run after the preset took 4 epochs), ``--rename ARM:FROM=TO`` calls it TO in that arm. The
last line printed is one JSON object. An arm reads its study's newest finished evaluation, or the one
named by ``STUDY@RUN_ID``; the JSON's ``runs`` says which.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
from pathlib import Path

import numpy as np


def choose_evaluation(study: str, found: list[tuple[str, int]], run_id: str | None) -> str:
    """The evaluation to read among a study's finished ones, ``(run id, start time)`` each: the one named
    by ``run_id``, else the newest (a study re-run under a new preset keeps its older evaluation)."""
    if not found:
        raise ValueError(f"study {study!r} has no finished evaluation with outcomes.parquet")
    ids = [r for r, _ in sorted(found, key=lambda f: f[1], reverse=True)]
    if run_id is None:
        return ids[0]
    if run_id not in ids:
        raise ValueError(
            f"study {study!r} has no finished evaluation {run_id!r}; it has {', '.join(ids)} (newest first)"
        )
    return run_id


def _judged_outcomes(client, spec: str):  # MlflowClient, DataFrame: imported lazily
    import pandas as pd

    study, _, run_id = spec.partition("@")
    exps = [e.experiment_id for e in client.search_experiments()]
    runs = client.search_runs(
        exps, f"tags.`ablations.sweep` = '{study}' and attributes.status = 'FINISHED'", max_results=5000
    )
    found = [r for r in runs if "outcomes.parquet" in {a.path for a in client.list_artifacts(r.info.run_id)}]
    try:
        chosen = choose_evaluation(study, [(r.info.run_id, r.info.start_time) for r in found], run_id or None)
    except ValueError as exc:
        raise SystemExit(f"pair_across: {exc}") from exc
    run = next(r for r in found if r.info.run_id == chosen)
    bank = json.loads(run.data.tags.get("ablations.upstream", "{}")).get("bank", "")  # the bank trial's key
    with tempfile.TemporaryDirectory() as tmp:
        df = pd.read_parquet(client.download_artifacts(run.info.run_id, "outcomes.parquet", tmp))
    df["model"] = df["model"].map(lambda m: re.sub(r":replicate:\d+", "", m))
    return run.info.run_id, bank, df


def parse_renames(specs: list[str], arms: list[str]) -> dict[str, dict[str, str]]:
    """``ARM:FROM=TO`` specs as {arm: {from: to}}; a spec of another shape or an unknown arm is refused."""
    out: dict[str, dict[str, str]] = {}
    for spec in specs:
        arm, sep, rest = spec.partition(":")
        old, eq, new = rest.partition("=")
        if not (sep and eq and arm and old and new):
            raise ValueError(
                f"--rename {spec!r}: expected ARM:FROM=TO, "
                "e.g. r0:student_4:label_fraction:0.1:epochs:4=student:label_fraction:0.1"
            )
        if arm not in arms:
            raise ValueError(f"--rename {spec!r}: no arm {arm!r}; the arms are {', '.join(arms)}")
        out.setdefault(arm, {})[old] = new
    return out


def renamed(df, mapping: dict[str, str], *, arm: str):  # DataFrame -> DataFrame
    """The arm's picks with its models renamed; a FROM the arm never picked with is refused."""
    missing = sorted(set(mapping) - set(df["model"]))
    if missing:
        raise ValueError(
            f"--rename: arm {arm!r} has no model {missing[0]!r}; it has {', '.join(sorted(set(df['model'])))}"
        )
    before = sorted(set(df["model"]))
    after = [mapping.get(m, m) for m in before]
    for name in sorted(set(after)):
        sources = [m for m, n in zip(before, after) if n == name]
        if len(sources) > 1:  # two recipes under one name would pool as one model's picks
            raise ValueError(
                f"--rename: in arm {arm!r}, {' and '.join(repr(m) for m in sources)} would both be {name!r}; "
                f"rename {name if name in sources else sources[0]!r} too"
            )
    return df.assign(model=df["model"].map(lambda m: mapping.get(m, m)))


def _paired(a, b) -> dict[str, float]:  # DataFrames
    from grasping.evaluation import PickRecord
    from grasping.sim_eval import paired_summary

    def records(df):
        return [PickRecord(**{k: row[k] for k in PickRecord.__dataclass_fields__}) for row in df.to_dict("records")]

    return paired_summary(records(a), records(b))


def _pooled(diffs: list, clusters: np.ndarray) -> dict[str, float]:
    from rates.intervals import cluster_sums_interval

    d = np.mean(diffs, axis=0)
    ids, inverse = np.unique(clusters, return_inverse=True)
    lo, hi = cluster_sums_interval(
        np.bincount(inverse, weights=d, minlength=len(ids)),
        np.bincount(inverse, minlength=len(ids)).astype(np.float64),
        n_boot=4000,
        seed=0,
        level=0.95,
    )
    return {"diff": float(d.mean()), "boot_ci_low": lo, "boot_ci_high": hi, "n": float(len(d))}


def _figure(result: dict) -> bytes:
    """The report's forest plot (``dashboards.paired``): each pair in each replicate (Newcombe and episode
    bootstrap, the bank's MDD in grey), then pooled (the bootstrap interval only)."""
    from dashboards.aggregate import Panel
    from dashboards.paired import PairedDiff, figure

    def diff(label: str, s: dict, *, pooled: bool = False) -> PairedDiff:
        low, high = (s["boot_ci_low"], s["boot_ci_high"]) if pooled else (s["ci_low"], s["ci_high"])
        nan = float("nan")
        return PairedDiff(
            label=label,
            diff=s["diff"],
            low=low,
            high=high,
            boot_low=s["boot_ci_low"],
            boot_high=s["boot_ci_high"],
            p=s.get("mcnemar_p", nan),
            only_first=int(s.get("only_first", 0)),
            only_second=int(s.get("only_second", 0)),
            n=int(s["n"]),
            mdd=s.get("mdd80", nan),
            proxy={},
        )

    points = []
    for pair, pooled in result["pooled"].items():
        points += [diff(f"{pair} ({arm})", s) for arm, s in result["each"][pair].items()]
        points.append(diff(f"{pair} (pooled)", pooled["mean"], pooled=True))
    return figure(Panel(points)).png


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--arm",
        action="append",
        required=True,
        help="NAME=STUDY[@RUN_ID]: a study's evaluation (its newest, or that run)",
    )
    ap.add_argument("--pair", nargs=2, action="append", default=[], metavar=("FIRST", "SECOND"))
    ap.add_argument(
        "--rename", action="append", default=[], metavar="ARM:FROM=TO", help="call a model another name in one arm"
    )
    ap.add_argument("--runs-dir", default="runs")
    ap.add_argument("--tracking-uri")
    ap.add_argument("--figure", help="PNG file: each pair in each replicate and pooled, as the report draws them")
    args = ap.parse_args()
    arms = dict(a.split("=", 1) for a in args.arm)
    try:
        renames = parse_renames(args.rename, list(arms))
    except ValueError as exc:
        ap.error(str(exc))
    from ablations.server import embedded_server
    from mlflow import MlflowClient

    def measure(uri: str) -> dict:
        client = MlflowClient(uri)
        got = {name: _judged_outcomes(client, study) for name, study in arms.items()}
        banks = {bank for _, bank, _ in got.values()}
        if len(banks) != 1:
            raise SystemExit(f"pair_across: the evaluations judged on different banks: {sorted(banks)}")
        out: dict = {
            "runs": {n: g[0] for n, g in got.items()},
            "bank_run": banks.pop(),
            "across": {},
            "pooled": {},
            "each": {},
        }
        try:
            frames = {n: renamed(g[2], renames.get(n, {}), arm=n).sort_values("unit") for n, g in got.items()}
        except ValueError as exc:
            raise SystemExit(f"pair_across: {exc}") from exc
        models = sorted(set.intersection(*(set(f.model) for f in frames.values())))
        names = list(frames)
        for m in models:  # replicate against replicate, each arm
            for i, a in enumerate(names):
                for b in names[i + 1 :]:
                    fa, fb = frames[a][frames[a].model == m], frames[b][frames[b].model == m]
                    out["across"][f"{m} {a} - {b}"] = _paired(fa, fb)
        for first, second in args.pair:  # the difference averaged over replicates
            diffs, clusters = [], None
            for n, f in frames.items():
                fa, fb = f[f.model == first].set_index("unit"), f[f.model == second].set_index("unit")
                if fa.empty or fb.empty:
                    raise SystemExit(f"pair_across: {n} has no picks of {first if fa.empty else second}")
                diffs.append(fa.success.astype(float).to_numpy() - fb.success.astype(float).loc[fa.index].to_numpy())
                clusters = fa.cluster.to_numpy()
                out["pooled"].setdefault(f"{first} - {second}", {})[n] = float(diffs[-1].mean())
                out["each"].setdefault(f"{first} - {second}", {})[n] = _paired(
                    fa.reset_index(), fb.loc[fa.index].reset_index()
                )
            out["pooled"][f"{first} - {second}"]["mean"] = _pooled(diffs, clusters)
        return out

    if args.tracking_uri:
        result = measure(args.tracking_uri)
    else:
        with embedded_server(Path(args.runs_dir).resolve()) as info:
            result = measure(info.uri)
    for name, s in result["across"].items():
        print(
            f"{name:60s} {100 * s['diff']:+5.1f} [{100 * s['ci_low']:+.1f}, {100 * s['ci_high']:+.1f}] "
            f"p={s['mcnemar_p']:.2g} {s['only_first']:.0f}/{s['only_second']:.0f}"
        )
    for name, s in result["pooled"].items():
        m = s["mean"]
        each = ", ".join(f"{k} {100 * v:+.1f}" for k, v in s.items() if k != "mean")
        ci = f"[{100 * m['boot_ci_low']:+.1f}, {100 * m['boot_ci_high']:+.1f}]"
        print(f"{name:60s} pooled {100 * m['diff']:+5.1f} {ci} ({each})")
    if args.figure:
        Path(args.figure).write_bytes(_figure(result))
        print(f"figure: {args.figure}")
    print(json.dumps(result), file=sys.stdout)


if __name__ == "__main__":
    main()
