"""The state of a folder tree, to show that a refused call changed nothing on disk."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def tree_state(root: Path) -> dict[str, str]:
    """``{relative path: what it is}`` of every entry under ``root`` (``root`` itself included),
    symlinks by their target (never followed), files by their sha256, folders as such;
    ``{}`` when ``root`` does not exist."""
    if not os.path.lexists(root):
        return {}
    state = {".": "link -> " + os.readlink(root) if root.is_symlink() else "folder"}
    if root.is_symlink():
        return state
    for folder, folders, files in os.walk(root):
        for name in folders + files:
            path = Path(folder) / name
            relative = str(path.relative_to(root))
            if path.is_symlink():
                state[relative] = "link -> " + os.readlink(path)
            elif path.is_dir():
                state[relative] = "folder"
            else:
                state[relative] = hashlib.sha256(path.read_bytes()).hexdigest()
    return state
