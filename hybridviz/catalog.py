"""The scenes a server or a command may read: one directory's files by id, and the files its user named.

A browser tab and a snapshot name a scene by its id (the file name without ``.toml``), never by a
path: only the files of one directory (``scenes/``, or ``--scenes DIR``) are looked up, and a path is
taken only from the command line, from the person who runs it. An id that names no file there gets
the same message whether some file of that name exists elsewhere or not, so a remote user learns
nothing about the disk.
"""

from __future__ import annotations

import re
from pathlib import Path

from hybridviz.errors import SceneError
from hybridviz.scene import SCENES_DIR, Scene, discover, load_scene

SCENE_ID = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]{0,99}")  # a file stem; no separators, no ".."


class Scenes:
    """The files of `directory` by id (read again at every look-up: a teacher may add one), plus the
    `paths` named on the command line (each by its file's stem; they win over a directory file of
    the same id)."""

    def __init__(self, directory: Path | str = SCENES_DIR, paths=()):
        self.directory = Path(directory)
        self.extra = {Path(p).stem: Path(p) for p in paths}

    def files(self) -> dict[str, Path]:
        """Every scene by id, sorted by id."""
        found = {**discover(self.directory), **self.extra}
        return dict(sorted(found.items()))

    def ids(self) -> tuple[str, ...]:
        return tuple(self.files())

    def path(self, scene_id) -> Path:
        """The file of `scene_id`; SceneError (one message for every id that is not one) otherwise."""
        files = self.files()
        if isinstance(scene_id, str) and SCENE_ID.fullmatch(scene_id) and scene_id in files:
            return files[scene_id]
        shown = repr(scene_id) if len(repr(scene_id)) <= 60 else repr(scene_id)[:57] + "..."
        raise SceneError(f"unknown scene {shown}: a scene is named by its id, one of "
                         f"{', '.join(files) or 'none'} (the .toml files in {self.directory.name}/)")

    def load(self, scene_id) -> Scene:
        """Load and validate the scene `scene_id` (SceneError naming its file and field)."""
        return load_scene(self.path(scene_id))


def from_command_line(scene: str | None, directory: Path | str | None = None) -> tuple[Scenes, str | None]:
    """The scenes of a command (``--scenes DIR``, default scenes/) and the id of its ``--scene``, which
    may be an id or, from the person who runs it, a path to a ``.toml`` file (added to the scenes)."""
    directory = SCENES_DIR if directory is None else Path(directory)
    if not directory.is_dir():
        raise SceneError(f"--scenes {directory}: not a directory (give the folder that holds the .toml files)")
    if scene is not None and (scene.endswith(".toml") or "/" in scene or "\\" in scene):
        path = Path(scene)
        if path.suffix != ".toml" or not path.is_file():
            raise SceneError(f"--scene {scene}: no such file (give a scene id or the path of a .toml file)")
        return Scenes(directory, paths=[path]), path.stem
    return Scenes(directory), scene
