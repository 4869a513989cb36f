"""Where the captures under an import's root are: its scenes and their videos.

Every format takes a root of captures the same way. A *capture* is what the format reads (a
folder of ``frame-*`` files, a COLMAP project, a transforms.json's folder, ...); a format's
``videos_of(path)`` says whether a path is one and lists its videos (one, or transforms-json's
``transforms_{train,val,test}.json``). Then ROOT is

- a capture: one scene (named after ROOT's folder);
- a folder of captures, ``ROOT/<scene>/``: a scene each;
- a folder of scene folders of captures, ``ROOT/<scene>/<sequence>/`` (7-Scenes' ``chess/seq-01``):
  a scene each, its captures its videos (their worlds must be the scene's one world);

and either of the last two per scene. Scenes come in sorted name order, a scene's videos in
sorted name order of their folders; folders starting with "." are passed over. A scene's name
is its folder's name, a video's its path from the scene's parent (``chess/seq-01``): the
manifest records both, and a pair dataset's split is keyed by the scene's.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from nrc_data.contract.fields import MAX_VIDEOS
from nrc_data.sources.collect import MAX_SCENES
from nrc_data.sources.imports import IngestError


VideosOf = Callable[[Path], "list[Path] | None"]


@dataclass(frozen=True)
class VideoSource:
    name: str  # its path from the scene's parent: "chess/seq-01"
    path: Path  # its folder (or its file, for a transforms_train.json)


@dataclass(frozen=True)
class SceneSource:
    name: str  # its folder's name: "chess"
    path: Path  # its folder
    videos: tuple[VideoSource, ...]


def find_scenes(root: Path, videos_of: VideosOf, capture: str) -> list[SceneSource]:
    """The scenes under ``root``; IngestError if it holds none (``capture`` says what a capture
    of the format looks like, for the message)."""
    root = Path(root)
    if not root.exists():
        raise IngestError(f"{root}: no such file or folder")
    if root.is_file() or videos_of(root):
        scene = root.parent if root.is_file() else root
        videos = videos_of(root)
        if not videos:
            raise IngestError(f"{root}: not {capture}")
        return [_scene(scene, videos)]
    scenes = []
    for child in _folders(root):
        videos = videos_of(child) or [v for sub in _folders(child) for v in (videos_of(sub) or [])]
        if videos:
            scenes.append(_scene(child, videos))
    if not scenes:
        raise IngestError(f"{root}: holds no capture: expected {capture} in ROOT, ROOT/<scene>/ or "
                          "ROOT/<scene>/<sequence>/")
    if len(scenes) > MAX_SCENES:
        raise IngestError(f"{root}: {len(scenes)} scenes; an import holds at most {MAX_SCENES}")
    return scenes


def _folders(path: Path) -> list[Path]:
    return sorted((p for p in path.iterdir() if p.is_dir() and not p.name.startswith(".")), key=lambda p: p.name)


def _scene(folder: Path, videos: list[Path]) -> SceneSource:
    name = folder.resolve().name or str(folder)
    if len(videos) > MAX_VIDEOS:
        raise IngestError(f"{folder}: {len(videos)} videos; a scene holds at most {MAX_VIDEOS}")

    def video_name(path: Path) -> str:  # by the paths as given: a symlinked file (cp -rs) resolves elsewhere
        rel = Path(os.path.relpath(path, folder)).as_posix()
        return name if rel == "." else f"{name}/{rel}"

    return SceneSource(name, folder, tuple(VideoSource(video_name(v), v) for v in videos))
