"""The affordance proxy refit with the trained policies' own picks: the judge's last lever of issue 15.

The proxy learns from the dataset's picks (a human-like oracle's and an exploring robot's), then judges
the picks of trained teachers and students, which it never saw: its balanced accuracy on them stayed near
0.55-0.62 at cpu scale where it was 0.73 on its own validation picks. ``refit_affordance`` trains the
proxy again from scratch, on the dataset's training picks and the policies' picks from one share of a
bank's states, and scores both the refit and the original proxy on the policies' picks from the other
share: the same held-out picks, so the two balanced accuracies compare directly.

The split is by the bank's clusters (the labeller episode a state was taken from: states of one bin), so
no held-out pick shares a bin with a fitted one; every model's picks of one state fall on the same side.
A banked state re-renders exactly (``SimCell.restore``), so the picks' heightmaps are rebuilt rather
than stored with the outcomes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated, Any

import numpy as np
from annotated_types import Interval

from grasping.context import StepContext
from grasping.data.table import GraspTable
from grasping.data.torch_dataset import GraspDataset
from grasping.learning.persist import load_model
from grasping.learning.proxy import balanced_accuracy_from, predict_at_labels, ranking_auc
from grasping.sim.bank import BANK_FILE, BankState, read_bank, sim_fingerprint
from grasping.sim.config import SimConfig
from grasping.sim_eval import OUTCOMES_FILE
from grasping.step_base import MODEL_FILE, Count, begin as _begin, derived_seed as _seed, inputs, reads
from grasping.step_data import dataset_and_splits, fit_and_save_proxy, split_part

HELDOUT_FILE = "heldout_picks.parquet"
POLICY_SOURCE = "robot"
"""The source the policies' picks carry in the proxy's data: executed picks with outcomes, as the robot's."""
_RENDER_CHUNK = 50

Holdout = Annotated[float, Interval(gt=0, lt=1)]
"""The share of the bank's clusters whose picks are held out, in (0, 1)."""


@inputs("data", "proxy", "bank", "judged")
@reads("sim", "proxy_net", "proxy_train", "augment", "n_angles")
def refit_affordance(ctx: StepContext, *, epochs: Count | None = None, holdout: Holdout = 0.5) -> dict[str, Any]:
    """The proxy trained on the dataset's training picks and the ``judged`` stage's picks (a bank
    evaluation's ``outcomes.parquet``) from ``1 - holdout`` of the ``bank``'s clusters; the refit and the
    original ``proxy`` scored on the picks of the other clusters (``heldout_balanced_accuracy``,
    ``base_heldout_balanced_accuracy``, and their ROC AUCs). The refit is kept at its best validation
    epoch on the dataset's validation picks, as the proxy is, and logged as a model: a later stage can
    judge with it."""
    scale = _begin(ctx)
    picks = policy_picks(ctx.upstream("judged").artifact(OUTCOMES_FILE))
    bank = read_bank(ctx.upstream("bank").artifact(BANK_FILE))
    if bank.sim_fingerprint != sim_fingerprint(scale.sim):
        raise ValueError(
            f"refit_affordance bank: {bank.path} was built in another cell (sim config {bank.sim_fingerprint}) "
            f"than this {scale.name!r} step's ({sim_fingerprint(scale.sim)})"
        )
    unknown = sorted(set(picks["unit"].tolist()) - {s.index for s in bank.states})
    if unknown:
        raise ValueError(
            f"refit_affordance judged: {len(unknown)} picks' states (first {unknown[0]}) are not in the bank "
            f"{bank.path}: the judged stage must have picked from this bank"
        )
    held_clusters = holdout_clusters(sorted(set(picks["cluster"].tolist())), holdout=holdout, seed=_seed(ctx, 70))
    held = np.isin(picks["cluster"], sorted(held_clusters))
    states = {s.index: s for s in bank.states}
    wanted = sorted(set(picks["unit"].tolist()))
    jobs = [
        (scale.sim, [states[i] for i in wanted[k : k + _RENDER_CHUNK]]) for k in range(0, len(wanted), _RENDER_CHUNK)
    ]
    depth = {i: d for chunk in ctx.map(_render_states, jobs) for i, d in chunk}
    fitted = picks_table(picks[~held], depth=depth, scale_angles=scale.n_angles, workspace=scale.sim.workspace)
    heldout = picks_table(picks[held], depth=depth, scale_angles=scale.n_angles, workspace=scale.sim.workspace)

    table, splits = dataset_and_splits(ctx)
    base_train = split_part(table, splits, "train")
    train = GraspDataset(
        GraspTable.concat([base_train, fitted]), n_angles=scale.n_angles, augment=scale.augment, seed=_seed(ctx, 71)
    )
    val = GraspDataset(split_part(table, splits, "val"), n_angles=scale.n_angles, augment=None, seed=0)
    model, history, kept = fit_and_save_proxy(
        ctx, scale=scale, train=train, val=val, epochs=epochs, seed=_seed(ctx, 72), meta={"refit": True}
    )

    base = load_model(ctx.upstream("proxy").artifact(MODEL_FILE))
    held_ds = GraspDataset(heldout, n_angles=scale.n_angles, augment=None, seed=0)
    batch = scale.proxy_train.eval_batch_size
    refit_probs, actual = predict_at_labels(model, held_ds, batch_size=batch, n_angles=scale.n_angles)
    base_probs, _ = predict_at_labels(base, held_ds, batch_size=batch, n_angles=scale.n_angles)
    _log_heldout(ctx, picks[held], refit=refit_probs, base=base_probs)
    result = {
        "role": "proxy",
        "heldout_balanced_accuracy": balanced_accuracy_from(refit_probs, actual),
        "base_heldout_balanced_accuracy": balanced_accuracy_from(base_probs, actual),
        "heldout_auc": ranking_auc(refit_probs, actual),
        "base_heldout_auc": ranking_auc(base_probs, actual),
        "balanced_accuracy": float(kept.get("val_balanced_accuracy", float("nan"))),
        "kept_epoch": int(kept.get("epoch", len(history) - 1)),
        "n_fitted_picks": len(fitted),
        "n_heldout_picks": len(heldout),
        "heldout_success_rate": float(actual.mean()),
        "n_heldout_clusters": len(held_clusters),
        "n_train": len(train),
        "n_val": len(val),
    }
    ctx.log_metrics({k: float(v) for k, v in result.items() if not isinstance(v, str)})
    return result


def policy_picks(path: Any) -> Any:
    """The bank picks of an evaluation's outcomes table (a pandas frame), refused naming the file when it
    holds no bank picks or lacks a column the refit reads."""
    import pandas as pd

    frame = pd.read_parquet(path)
    needed = ("model", "mode", "unit", "cluster", "row", "col", "angle_index", "n_angles", "success", "proxy_prob")
    missing = [c for c in needed if c not in frame.columns]
    if missing:
        raise ValueError(f"refit_affordance judged: {path} lacks the columns {', '.join(missing)}")
    frame = frame[frame["mode"] == "bank"].reset_index(drop=True)
    if frame.empty:
        raise ValueError(f"refit_affordance judged: {path} holds no bank picks (the judged stage runs mode: bank)")
    return frame


def holdout_clusters(clusters: Sequence[int], *, holdout: float, seed: int) -> set[int]:
    """``holdout`` of ``clusters`` (at least one, and at least one left to fit), drawn by ``seed``."""
    if len(clusters) < 2:
        raise ValueError(f"refit_affordance: the picks come from {len(clusters)} cluster(s); a split needs two")
    n = min(len(clusters) - 1, max(1, round(holdout * len(clusters))))
    rng = np.random.default_rng(seed)
    return {int(c) for c in rng.choice(np.asarray(clusters), size=n, replace=False)}


def picks_table(frame: Any, *, depth: dict[int, np.ndarray], scale_angles: int, workspace: Any) -> GraspTable:
    """The picks as proxy training rows: each on its state's heightmap, one scene per state."""
    from grasping.types import Attempt

    attempts = [
        Attempt(
            scene_id=f"bank-state-{int(p.unit)}",
            depth_m=depth[int(p.unit)],
            row=int(p.row),
            col=int(p.col),
            angle_index=int(p.angle_index),
            n_angles=int(p.n_angles),
            success=bool(p.success),
            source=POLICY_SOURCE,
        )
        for p in frame.itertuples(index=False)
    ]
    return GraspTable.from_attempts(attempts, workspace=workspace, n_angles=scale_angles)


def _render_states(job: tuple[SimConfig, list[BankState]]) -> list[tuple[int, np.ndarray]]:
    from grasping.sim.cell import SimCell

    config, states = job
    out = []
    with SimCell(config, seed=0) as cell:
        for state in states:
            cell.restore(state.blocks, scene_index=state.index)
            out.append((state.index, cell.observe().depth_m))
    return out


def _log_heldout(ctx: StepContext, frame: Any, *, refit: np.ndarray, base: np.ndarray) -> None:
    out = frame[["model", "unit", "cluster", "row", "col", "angle_index", "n_angles", "success", "proxy_prob"]].copy()
    out["base_prob"] = base
    out["refit_prob"] = refit
    path = ctx.workdir / HELDOUT_FILE
    out.to_parquet(path, index=False)
    ctx.log_artifact(path)


def heldout_gain(frame: Any, *, n_boot: int = 2000, seed: int = 0) -> dict[str, float]:
    """Refit - original on the held-out picks (a ``heldout_picks.parquet`` frame): the differences of
    balanced accuracy and of ROC AUC, each with a 95% percentile interval over the held-out bins
    resampled whole (the picks of one bin are correlated, as in every paired interval of the bank)."""
    y = frame["success"].to_numpy(np.float64)
    refit, base = frame["refit_prob"].to_numpy(np.float64), frame["base_prob"].to_numpy(np.float64)
    clusters = frame["cluster"].to_numpy()
    ids = np.unique(clusters)
    members = [np.flatnonzero(clusters == c) for c in ids]

    def gains(rows: np.ndarray) -> tuple[float, float]:
        yy = y[rows]
        return (
            balanced_accuracy_from(refit[rows], yy) - balanced_accuracy_from(base[rows], yy),
            ranking_auc(refit[rows], yy) - ranking_auc(base[rows], yy),
        )

    rng = np.random.default_rng(seed)
    resampled = (np.concatenate([members[i] for i in rng.integers(0, len(ids), len(ids))]) for _ in range(n_boot))
    draws = np.array([gains(rows) for rows in resampled])
    point = gains(np.arange(len(y)))
    lo, hi = np.nanpercentile(draws, [2.5, 97.5], axis=0)
    return {
        "bacc_gain": point[0],
        "bacc_gain_ci_low": float(lo[0]),
        "bacc_gain_ci_high": float(hi[0]),
        "auc_gain": point[1],
        "auc_gain_ci_low": float(lo[1]),
        "auc_gain_ci_high": float(hi[1]),
        "heldout_clusters": len(ids),
    }
