"""The Python environment a sweep ran in: every installed distribution with its version, and a digest.

A sweep's numbers depend on more than its commit: the project pins torch, but a new pybullet release
moves every simulated pick and a new numpy may round a float otherwise, so a rerun of the same commit
on a new machine can give other data, banks and models. The sweep logs the list as its parent run's
``environment.txt`` and tags the parent and every trial run it creates with the list's digest
(``ablations.env_sha256``): two runs made in different environments can be told apart by a tag, and
the two lists say what differed. Reuse does not look at it (a finished trial stays valid when a
package is upgraded; ``--force`` a stage to remake it).
"""

from __future__ import annotations

import functools
import hashlib
import platform
import re
from importlib import metadata

TAG_ENV = "ablations.env_sha256"
ENVIRONMENT_ARTIFACT = "environment.txt"


def _normal(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


@functools.cache
def environment_lines() -> tuple[str, ...]:
    """``python==X.Y.Z`` then every installed distribution as ``name==version``, sorted by name (the first
    of two with one name, as the import system would find it)."""
    found: dict[str, str] = {}
    for dist in metadata.distributions():
        name = dist.metadata.get("Name")
        if name and _normal(name) not in found:
            found[_normal(name)] = f"{_normal(name)}=={dist.version}"
    return (f"python=={platform.python_version()}", *(found[k] for k in sorted(found)))


def environment_text() -> str:
    """The list as the artifact holds it, one requirement a line."""
    return "\n".join(environment_lines()) + "\n"


def environment_digest() -> str:
    """SHA-256 of ``environment_text()``, 16 hex digits: equal for runs made in the same environment."""
    return hashlib.sha256(environment_text().encode()).hexdigest()[:16]
