"""The git commit of a checkout (and whether it has uncommitted changes), for run tags."""

from __future__ import annotations

import subprocess
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class GitInfo:
    """Where the code of a sweep came from."""

    commit: str | None
    """Full sha of HEAD; None outside a repository or before the first commit."""
    dirty: bool
    """True if tracked or untracked (not ignored) files differ from HEAD."""
    root: Path | None
    """Top-level directory of the checkout, if any."""

    @property
    def commit_tag(self) -> str:
        """The value logged as ``mlflow.source.git.commit``."""
        return self.commit or "unknown"


def _git(args: list[str], cwd: Path) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def git_info(path: Path | str) -> GitInfo:
    """Git state of the checkout that contains ``path`` (a file or directory)."""
    path = Path(path).resolve()
    cwd = path if path.is_dir() else path.parent
    root = _git(["rev-parse", "--show-toplevel"], cwd)
    if root is None:
        return GitInfo(commit=None, dirty=False, root=None)
    commit = _git(["rev-parse", "--verify", "--quiet", "HEAD"], cwd) or None
    status = _git(["--no-optional-locks", "status", "--porcelain", "--untracked-files=normal"], cwd)
    return GitInfo(commit=commit, dirty=bool(status), root=Path(root))
