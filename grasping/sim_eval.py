"""Sharded simulated evaluation: which jobs the actors run, and what their picks add up to.

``run_episodes`` hands every model the same episodes (scene ``e`` of the evaluation seed) in waves until
each has its N picks, and keeps the first N in episode order: the same picks whether one actor ran them
or sixty-four. ``run_bank`` has every model pick once from every state of a bank, in shards. Both take a
``map_fn`` (a ctx's ``map``, a pool of actors on the platform) and return ``PickRecord`` rows;
``model_summary`` and ``paired_summary`` turn those into the statistics the design supports,
``write_outcomes`` into the Parquet table that reports and notebooks read, and ``report_evaluation`` into
the step's result: ``role: evaluation``, a ``table`` of each model's success, and the statistics.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import numpy as np

from grasping.context import StepContext
from grasping.episode import EVALUATION_ROLE
from grasping.evaluation import MODES, BankJob, EpisodeJob, EvalSetup, EvalWorker, JobResult, PickRecord
from grasping.sim.bank import BankState
from grasping.stats import (
    cluster_bootstrap_interval,
    mcnemar_exact_p,
    paired_bootstrap_interval,
    paired_interval,
    paired_mdd,
    wilson_interval,
)

MapFn = Callable[..., list]
OUTCOMES_FILE = "outcomes.parquet"
BANK_SHARD = 25
"""Bank states per job: large enough to amortise a job's overhead, small enough to balance actors."""
_MAX_WAVES = 50


def _serial_map(fn: Callable, items: Iterable, **_: Any) -> list:
    return [fn(i) for i in items]


def run_episodes(
    *,
    setup: EvalSetup,
    picks: int,
    map_fn: MapFn | None = None,
    num_workers: int | None = None,
    record_episodes: int = 0,
    on_wave: Callable[[dict[str, int]], None] | None = None,
    worker: EvalWorker | None = None,
    completed: Mapping[tuple[str, int], JobResult] | None = None,
) -> tuple[dict[str, list[PickRecord]], dict[tuple[str, int], bytes], list[JobResult]]:
    """Each model's first ``picks`` picks over episodes 0, 1, 2, ... (every model the same episodes).

    Returns the records by model (in episode and pick order), the recordings of the first
    ``record_episodes`` episodes of each model by (model, episode), and every job's result (for costs).
    ``worker``: what the actors run (default ``EvalWorker(setup)``). ``completed``: jobs finished by an
    earlier, interrupted run of the same evaluation (``grasping.eval_ledger``), by (model, episode); they
    are not run again, and the waves are planned as before, so the result is the uninterrupted run's."""
    if isinstance(picks, bool) or not isinstance(picks, int) or picks < 1:
        raise ValueError(f"picks={picks!r}: must be an integer >= 1")
    map_fn = map_fn or _serial_map
    models = list(setup.models)
    done: dict[tuple[str, int], JobResult] = {}
    next_episode = {m: 0 for m in models}
    # A first wave of about a quarter of the picks at the most a model could make per episode (a good one
    # clears the bin, some picks failing: up to ~2 per block), so it never overshoots; later waves are
    # sized by the picks per episode seen so far. (A first wave sized for 0.6 picks per block did twice
    # the picks asked of a trained model.)
    per_episode_guess = max(1.0, 2.0 * setup.sim.n_blocks)
    results: list[JobResult] = []
    kept = completed or {}
    for _ in range(_MAX_WAVES):
        wave: list[EpisodeJob] = []
        for m in models:
            got = sum(len(done[(m, e)].records) for e in range(next_episode[m]))
            if got >= picks:
                continue
            seen = next_episode[m]
            rate = got / seen if seen and got else per_episode_guess
            # a few percent over what the episodes so far say: a short last wave costs an actor start-up
            share = 1.03 if seen else 0.25
            n = max(1, math.ceil((picks - got) / max(rate, 1.0) * share))
            if not seen and num_workers:
                n = max(n, math.ceil(num_workers / len(models)))
            wave += [
                EpisodeJob(model=m, episode=e, record=e < record_episodes)
                for e in range(next_episode[m], next_episode[m] + n)
            ]
            next_episode[m] += n
        if not wave:
            break
        # Interleave the models so that both progress together on any number of actors.
        wave.sort(key=lambda j: (j.episode, models.index(j.model)))
        todo = [j for j in wave if (j.model, j.episode) not in kept]
        out = (
            map_fn(worker or EvalWorker(setup), todo, **({"num_workers": num_workers} if num_workers else {}))
            if todo
            else []
        )
        fresh = {(j.model, j.episode): res for j, res in zip(todo, out)}
        for job in wave:
            key = (job.model, job.episode)
            done[key] = fresh[key] if key in fresh else kept[key]
            results.append(done[key])
        if on_wave is not None:
            on_wave({m: sum(len(done[(m, e)].records) for e in range(next_episode[m])) for m in models})
    else:
        raise RuntimeError(f"run_episodes: not {picks} picks after {_MAX_WAVES} waves of episodes")
    by_model: dict[str, list[PickRecord]] = {}
    for m in models:
        rows = [r for e in range(next_episode[m]) for r in done[(m, e)].records]
        by_model[m] = rows[:picks]
    recordings = {(m, e): done[(m, e)].recording for (m, e) in done if done[(m, e)].recording is not None}
    return by_model, recordings, results  # type: ignore[return-value]


def run_bank(
    *,
    setup: EvalSetup,
    states: Sequence[BankState],
    map_fn: MapFn | None = None,
    num_workers: int | None = None,
    shard: int = BANK_SHARD,
) -> tuple[dict[str, list[PickRecord]], list[JobResult]]:
    """Every model's pick on every state, by model in state order, and every job's result."""
    if not states:
        raise ValueError("run_bank: the bank holds no states")
    map_fn = map_fn or _serial_map
    models = list(setup.models)
    chunks = [tuple(states[i : i + shard]) for i in range(0, len(states), shard)]
    jobs = [BankJob(model=m, states=c) for c in chunks for m in models]
    out = map_fn(EvalWorker(setup), jobs, **({"num_workers": num_workers} if num_workers else {}))
    by_model: dict[str, list[PickRecord]] = {m: [] for m in models}
    for job, res in zip(jobs, out):
        by_model[job.model].extend(res.records)
    for rows in by_model.values():
        rows.sort(key=lambda r: r.unit)
    return by_model, out


def model_summary(rows: Sequence[PickRecord], *, seed: int = 0) -> dict[str, float]:
    """Success of one model's picks with the Wilson interval (independent picks) and a bootstrap over
    clusters (picks sharing a bin: an episode, or the labeller episode of bank states)."""
    n = len(rows)
    k = sum(r.success for r in rows)
    lo, hi = wilson_interval(k, n)
    clusters: dict[int, list[int]] = {}
    for r in rows:
        clusters.setdefault(r.cluster, [0, 0])
        clusters[r.cluster][0] += int(r.success)
        clusters[r.cluster][1] += 1
    counts = list(clusters.values())
    blo, bhi = cluster_bootstrap_interval([c[0] for c in counts], [c[1] for c in counts], seed=seed)
    return {
        "picks": float(n),
        "successes": float(k),
        "success_rate": k / n if n else float("nan"),
        "ci_low": lo,
        "ci_high": hi,
        "boot_ci_low": blo,
        "boot_ci_high": bhi,
        "clusters": float(len(counts)),
    }


def paired_summary(first: Sequence[PickRecord], second: Sequence[PickRecord], *, seed: int = 0) -> dict[str, float]:
    """Two models on the same bank states: the difference first - second, Newcombe's paired interval, a
    bootstrap interval over the states' labeller episodes, exact McNemar, discordant counts, and the
    smallest difference this bank detects at 80% power."""
    a_by = {r.unit: r for r in first}
    b_by = {r.unit: r for r in second}
    if set(a_by) != set(b_by):
        raise ValueError(f"paired_summary: the models picked on different states ({len(a_by)} and {len(b_by)})")
    units = sorted(a_by)
    x = [a_by[u].success for u in units]
    y = [b_by[u].success for u in units]
    both = sum(1 for i, j in zip(x, y) if i and j)
    only_a = sum(1 for i, j in zip(x, y) if i and not j)
    only_b = sum(1 for i, j in zip(x, y) if j and not i)
    neither = len(units) - both - only_a - only_b
    n = len(units)
    lo, hi = paired_interval(both, only_a, only_b, neither)
    blo, bhi = paired_bootstrap_interval(x, y, [a_by[u].cluster for u in units], seed=seed)
    return {
        "n": float(n),
        "diff": (only_a - only_b) / n if n else float("nan"),
        "ci_low": lo,
        "ci_high": hi,
        "boot_ci_low": blo,
        "boot_ci_high": bhi,
        "mcnemar_p": mcnemar_exact_p(only_a, only_b),
        "only_first": float(only_a),
        "only_second": float(only_b),
        "both": float(both),
        "neither": float(neither),
        "mdd80": paired_mdd(n, (only_a + only_b) / n if n else 0.0),
    }


def pairs(models: Sequence[str]) -> list[tuple[str, str]]:
    """Every pair of models as (later, earlier) in the study's order: ``[teacher, student]`` gives
    (student, teacher), whose difference reads student - teacher."""
    return [(b, a) for a, b in itertools.combinations(models, 2)]


def write_outcomes(path: Path, rows: Iterable[PickRecord]) -> Path:
    """Every pick as one row of a Parquet table (columns: the ``PickRecord`` fields)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    names = [f.name for f in fields(PickRecord)]
    data = [asdict(r) for r in rows]
    table = (
        pa.table({name: [d[name] for d in data] for name in names})
        if data
        else pa.table({name: pa.array([], type=pa.float64()) for name in names})
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
    return path


def costs(results: Sequence[JobResult]) -> dict[str, float]:
    """Where the actors' time went: the policy's share of the per-pick time, picks per CPU second."""
    rows = [r for res in results for r in res.records]
    policy = float(np.sum([r.policy_s for r in rows])) if rows else 0.0
    sim = float(np.sum([r.sim_s for r in rows])) if rows else 0.0
    cpu = float(np.sum([res.cpu_s for res in results]))
    return {
        "policy_share": policy / (policy + sim) if policy + sim > 0 else float("nan"),
        "picks_per_cpu_s": len(rows) / cpu if cpu > 0 else float("nan"),
        "ms_per_pick_policy": 1e3 * policy / len(rows) if rows else float("nan"),
        "ms_per_pick_sim": 1e3 * sim / len(rows) if rows else float("nan"),
        "actor_processes": float(len({res.pid for res in results})),
    }


PROXY_PROTOCOLS = {"human": "", "teacher": "teacher_angle_"}
"""How the proxy judges a model on the validation scenes -> the prefix of its metrics: ``human`` at the
human-labelled angle, ``teacher`` (the paper's protocol) a student at its teacher's choice among the K
angles it sampled (a teacher, which has no teacher, is judged at the human angle in both)."""
PROXY_STATISTICS = {"last": "proxy_success_rate", "ema": "proxy_success_rate_ema"}
"""Which of a model's per-epoch proxy rates: ``last`` its last epoch (the same meaning for every model),
``ema`` the paper's exponential moving average (alpha 0.8) over its epochs."""


def proxy_verdicts(
    *, first: Mapping[str, Any], second: Mapping[str, Any], protocols: Sequence[str], statistics: Sequence[str]
) -> dict[str, float]:
    """The proxy's difference first - second (from the two models' training results) under each judging
    protocol and statistic, as ``proxy_<protocol>_<statistic>``; absent where a result lacks the rate."""
    out = {}
    for protocol in protocols:
        for statistic in statistics:
            rates = []
            for result in (first, second):
                key = PROXY_STATISTICS[statistic]
                prefixed = f"{PROXY_PROTOCOLS[protocol]}{key}"
                value = result.get(prefixed, result.get(key))
                rates.append(float(value) if isinstance(value, (int, float)) else math.nan)
            if all(math.isfinite(r) for r in rates):
                out[f"proxy_{protocol}_{statistic}"] = rates[0] - rates[1]
    return out


def report_evaluation(
    ctx: StepContext,
    *,
    mode: str,
    by_model: dict[str, list[PickRecord]],
    jobs: list,
    wall_s: float,
    score_with_proxy: bool,
    compare: Sequence[tuple[str, str]] | None = None,
    trained: Mapping[str, Mapping[str, Any]] | None = None,
    proxy_protocols: Sequence[str] = tuple(PROXY_PROTOCOLS),
    proxy_statistics: Sequence[str] = tuple(PROXY_STATISTICS),
) -> dict[str, Any]:
    """Per-model and per-pair statistics as metrics and result, every pick as ``outcomes.parquet``;
    ``compare``: the pairs (first, second) to difference, default every pair (``pairs``). ``trained``:
    each model's training result, from which every pair also gets the proxy's difference under each of
    ``proxy_protocols`` and ``proxy_statistics`` (``proxy_verdicts``), beside the simulated one."""
    rows = [r for name in by_model for r in by_model[name]]
    ctx.log_artifact(write_outcomes(ctx.workdir / OUTCOMES_FILE, rows))
    table: dict[str, Any] = {}
    result: dict[str, Any] = {"role": EVALUATION_ROLE, "mode": mode, "wall_s": wall_s, "models": list(by_model)}
    for name, picked in by_model.items():
        summary = model_summary(picked)
        ctx.log_metrics({f"{name}_{k}": v for k, v in summary.items()})
        table[f"{name}_success"] = summary["success_rate"]
        table[f"{name}_95ci"] = f"{summary['ci_low']:.3f}-{summary['ci_high']:.3f}"
        table[f"{name}_picks"] = int(summary["picks"])
        result.update(
            {
                f"{name}_success_rate": summary["success_rate"],
                f"{name}_attempts": int(summary["picks"]),
                f"{name}_ci": [summary["ci_low"], summary["ci_high"]],
                f"{name}_boot_ci": [summary["boot_ci_low"], summary["boot_ci_high"]],
                f"{name}_{'episodes' if mode == 'episodes' else 'clusters'}": int(summary["clusters"]),
            }
        )
    if mode == "bank":
        paired: dict[str, dict[str, float]] = {}
        for first, second in pairs(list(by_model)) if compare is None else compare:
            if first not in by_model or second not in by_model:
                raise ValueError(
                    f"evaluate_in_sim pairs: [{first!r}, {second!r}] names a model this evaluation "
                    f"did not judge; it judged {', '.join(by_model)}"
                )
            summary = paired_summary(by_model[first], by_model[second])
            if trained and first in trained and second in trained:
                summary.update(
                    proxy_verdicts(
                        first=trained[first],
                        second=trained[second],
                        protocols=proxy_protocols,
                        statistics=proxy_statistics,
                    )
                )
            paired[f"{first} vs {second}"] = summary
            ctx.log_metrics({f"paired/{first} vs {second}/{k}": v for k, v in summary.items() if np.isfinite(v)})
        result["paired"] = paired
        if len(paired) == 1:
            (only,) = paired.values()
            table["diff"] = f"{only['diff']:+.3f} [{only['ci_low']:+.3f}, {only['ci_high']:+.3f}]"
            table["mcnemar_p"] = round(only["mcnemar_p"], 4)
    spend = costs(jobs)
    ctx.log_metrics({"eval_wall_s": wall_s, **{f"eval_{k}": v for k, v in spend.items() if np.isfinite(v)}})
    result.update(spend)
    if score_with_proxy:
        agreement = proxy_agreement(rows)
        ctx.log_metrics({k: float(v) for k, v in agreement.items()})
        for name, picked in by_model.items():
            ctx.log_metrics({f"{name}_{k}": float(v) for k, v in proxy_agreement(picked).items()})
        result.update(agreement)
        if "proxy_balanced_accuracy" in agreement:
            table["proxy_bal_acc"] = round(agreement["proxy_balanced_accuracy"], 3)
    return {"table": table, **result}


def proxy_agreement(rows: list[PickRecord]) -> dict[str, float]:
    """How well the proxy's verdicts (probability > 0.5) match the simulated outcomes of the same picks, and how
    well its probabilities rank them (``proxy_auc``, where both outcomes occur)."""
    from grasping.learning.proxy import balanced_accuracy_from, ranking_auc

    scored = [r for r in rows if np.isfinite(r.proxy_prob)]
    if not scored:
        return {"proxy_picks": 0}
    probs = np.array([r.proxy_prob for r in scored])
    actual = np.array([float(r.success) for r in scored])
    agreement = {
        "proxy_balanced_accuracy": balanced_accuracy_from(probs, actual),
        "proxy_accuracy": float(((probs > 0.5) == (actual > 0.5)).mean()),
        "proxy_mean_prob": float(probs.mean()),
        "proxy_picks": len(scored),
    }
    auc = ranking_auc(probs, actual)  # undefined where every pick succeeded (or failed)
    return agreement | ({"proxy_auc": auc} if np.isfinite(auc) else {})


INFERENCE = ("local", "served")
"""Where an evaluation's models run: in every actor, or in one batching service (``ctx.serve``)."""


def evaluation_problem(
    *,
    mode: Any,
    picks: Any,
    models: Any,
    record_episodes: Any,
    inference: Any = "local",
    proxy_protocols: Any = tuple(PROXY_PROTOCOLS),
    proxy_statistics: Any = tuple(PROXY_STATISTICS),
) -> tuple[str, str] | None:
    """The first bad parameter of an evaluation as (field, what is allowed), or None."""
    for field, given, allowed in (
        ("proxy_protocols", proxy_protocols, PROXY_PROTOCOLS),
        ("proxy_statistics", proxy_statistics, PROXY_STATISTICS),
    ):
        if not isinstance(given, (list, tuple)) or not given:
            return field, f"{given!r}: must be a non-empty list; allowed names: {', '.join(allowed)}"
        for name in given:
            if name not in allowed:
                return field, f"{name!r} is not one; allowed: {', '.join(allowed)}"
    if inference not in INFERENCE:
        return "inference", f"{inference!r}: allowed: {', '.join(INFERENCE)}"
    if mode not in MODES:
        return "mode", f"{mode!r} is not a mode; allowed: {', '.join(MODES)}"
    if picks is not None and (isinstance(picks, bool) or not isinstance(picks, int) or picks < 1):
        return "picks", f"{picks!r}: must be an integer >= 1 (picks per model; in bank mode, states used)"
    if mode == "episodes" and picks is None:
        return "picks", "episodes mode needs picks (picks per model, e.g. 25000 as in the paper)"
    if not isinstance(models, (list, tuple)) or not models or len(set(models)) != len(models):
        return "models", (
            f"{models!r}: must be a non-empty list of distinct upstream stage names "
            "(or registered models, models:/NAME@ALIAS)"
        )
    if isinstance(record_episodes, bool) or not isinstance(record_episodes, int) or record_episodes < 0:
        return "record_episodes", f"{record_episodes!r}: must be an integer >= 0"
    return None
