"""The intervals and tests the science reports its success rates with.

They live in ``rates.intervals`` (numpy only), so that the report pools seeds with the very same Wilson
interval without importing ``grasping``; the science's modules keep importing them from here.
"""

from rates.intervals import (
    Z80_POWER,
    Z95,
    cluster_bootstrap_interval,
    cluster_sums_interval,
    mcnemar_exact_p,
    paired_bootstrap_interval,
    paired_interval,
    paired_mdd,
    wilson_interval,
)

__all__ = [
    "Z80_POWER",
    "Z95",
    "cluster_bootstrap_interval",
    "cluster_sums_interval",
    "mcnemar_exact_p",
    "paired_bootstrap_interval",
    "paired_interval",
    "paired_mdd",
    "wilson_interval",
]
