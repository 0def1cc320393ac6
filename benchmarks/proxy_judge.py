"""How good a judge the affordance proxy is, read from a finished sweep's artifacts: its balanced
accuracy on the picks the trained policies made in the simulator (every ``outcomes.parquet`` of the
sweep's evaluation runs scored with ``score_with_proxy: true``) and on the dataset's validation picks
(the proxy's own training run). The issue's target at cpu scale: >= 0.70 on the policies' picks.
Beside it, threshold-free: the proxy's ROC AUC on those picks, and the ceiling any single threshold could
reach on them (where the ceiling is below 0.70, no calibration of the judge meets the target; a better
ranking is needed). Where the sweep has a ``refit_affordance`` trial (the proxy trained again with the
policies' picks of half the bank's bins), its held-out balanced accuracy and the original proxy's on the
same held-out picks, and the refit's gain in both with intervals over the held-out bins
(``proxy_refit_heldout``).

The last line printed is one JSON object.

    python benchmarks/proxy_judge.py SWEEP [--runs-dir runs | --tracking-uri URI]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

REFIT_KEYS = (
    "heldout_balanced_accuracy",
    "base_heldout_balanced_accuracy",
    "heldout_auc",
    "base_heldout_auc",
    "balanced_accuracy",
    "n_fitted_picks",
    "n_heldout_picks",
)


def balanced_accuracy(probs: np.ndarray, actual: np.ndarray, *, threshold: float = 0.5) -> float:
    from grasping.learning.proxy import balanced_accuracy_from

    return float(
        balanced_accuracy_from(np.asarray(probs, np.float64), np.asarray(actual, np.float64), threshold=threshold)
    )


def ranking_auc(probs: np.ndarray, actual: np.ndarray) -> float:
    from grasping.learning.proxy import ranking_auc as auc

    return auc(probs, actual)


def best_threshold_balanced_accuracy(probs: np.ndarray, actual: np.ndarray) -> float:
    """The highest balanced accuracy of ``probs > t`` over every threshold t between observed values."""
    cuts = np.unique(probs)
    return max(balanced_accuracy(probs, actual, threshold=float(t)) for t in np.r_[cuts[0] - 1.0, cuts])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep")
    ap.add_argument("--runs-dir", default="runs", help="runs root of the embedded server (default ./runs)")
    ap.add_argument("--tracking-uri", help="an MLflow server instead of the runs dir's")
    args = ap.parse_args()
    import pandas as pd
    from ablations.readback import read_sweep
    from ablations.server import embedded_server
    from ablations.track import FINISHED, REUSED, Tracker
    from mlflow import MlflowClient

    def measure(uri: str) -> dict:
        client = MlflowClient(uri)
        found = read_sweep(Tracker(uri), args.sweep)
        if found is None:
            print(f"proxy_judge: no sweep named {args.sweep!r} on {uri}", file=sys.stderr)
            raise SystemExit(2)
        _, records = found
        frames, validation, judges, refits = [], {}, set(), []
        for rec in records:
            if not rec.run_id or rec.status not in (FINISHED, REUSED):
                continue
            if rec.result and "heldout_balanced_accuracy" in rec.result:
                from grasping.proxy_refit import HELDOUT_FILE, heldout_gain

                with tempfile.TemporaryDirectory() as tmp:
                    held = pd.read_parquet(client.download_artifacts(rec.run_id, HELDOUT_FILE, tmp))
                gain = {k: round(float(v), 4) for k, v in heldout_gain(held).items()}
                refits.append({**{k: rec.result[k] for k in REFIT_KEYS if k in rec.result}, **gain})
            if rec.result and "balanced_accuracy" in rec.result and "n_val" in rec.result:
                validation[rec.key] = float(rec.result["balanced_accuracy"])
            names = {a.path for a in client.list_artifacts(rec.run_id)}
            if "outcomes.parquet" in names:
                with tempfile.TemporaryDirectory() as tmp:
                    df = pd.read_parquet(client.download_artifacts(rec.run_id, "outcomes.parquet", tmp))
                df = df[np.isfinite(df.proxy_prob)]
                if len(df):
                    judges.add(rec.upstream.get("proxy"))
                    frames.append(df.assign(run=rec.name))
        if not frames:
            print(
                f"proxy_judge: sweep {args.sweep!r} has no evaluation with proxy-scored picks (score_with_proxy: true)",
                file=sys.stderr,
            )
            raise SystemExit(2)
        picks = pd.concat(frames)
        probs, actual = picks.proxy_prob.to_numpy(np.float64), picks.success.to_numpy(np.float64)
        per_run = {
            name: round(balanced_accuracy(g.proxy_prob.to_numpy(), g.success.to_numpy()), 4)
            for name, g in picks.groupby("run")
        }
        for name, value in per_run.items():
            print(f"{name}: balanced accuracy {value:.3f} on its picks", file=sys.stderr)
        on_picks = balanced_accuracy(probs, actual)
        scoring = [validation[key] for key in judges if key in validation] or list(validation.values())
        return {
            "proxy_bacc_policy_picks": round(on_picks, 4),
            # the validation of the proxy that scored these picks (a sweep may train more than one)
            "proxy_bacc_validation": round(float(np.mean(scoring)), 4) if scoring else None,
            "proxy_bacc_by_run": per_run,
            # threshold-free: how well the proxy ranks the policies' successes above their failures; and
            # the best balanced accuracy any one threshold could reach on these picks (a ceiling read off
            # the judged picks themselves, so never a judge's setting)
            "proxy_auc_policy_picks": round(ranking_auc(probs, actual), 4),
            "proxy_bacc_ceiling_any_threshold": round(best_threshold_balanced_accuracy(probs, actual), 4),
            "picks": int(len(picks)),
            "target_met_ge_0_70": bool(on_picks >= 0.70),
            # grasping.proxy_refit: the proxy trained again with the policies' picks of half the bank's
            # bins, and the original, both on the picks of the other half (one entry per refit trial)
            "proxy_refit_heldout": [
                {k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()} for r in refits
            ],
        }

    if args.tracking_uri:
        result = measure(args.tracking_uri)
    else:
        with embedded_server(Path(args.runs_dir).resolve()) as info:
            result = measure(info.uri)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
