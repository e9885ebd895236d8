"""Datasets: one sample type (:class:`LayoutSample`) and one entry point (:func:`open_dataset`).

>>> train = open_dataset("synthetic", n=100, seed=0, split="train")
>>> floor_lat, ceil_lat, depth_m = train[0].columns(1024)

A data spec may also mix datasets: parts joined by ``" + "`` (spaces around the plus),
each optionally repeated ``N*`` times per pass, e.g.
``synthetic:n=500,seed=0 + 17*zind:/data/zind_sample,selection=all``: 500 synthetic rooms
and 17 copies of the real panoramas in one training set (each copy gets its own
augmentation draws, which depend on the item's index). Options such as ``split`` apply to
every part. A ``+`` without spaces (``appearance_rooms=a+b``) is part of an option value.
"""

from __future__ import annotations

import bisect
import re
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from u2rle.data.sample import LayoutSample, read_panorama, resize_panorama

__all__ = ["LayoutSample", "SampleList", "MixedSamples", "open_dataset", "parse_data_spec", "split_mix",
           "read_panorama", "resize_panorama"]

DATASETS = ("zind", "horizonnet", "synthetic")
SPLITS = ("train", "val", "test")


class SampleList(Sequence[LayoutSample]):
    """An immutable list of samples that also records what was skipped and why.

    ``skipped_items`` lists ``(item, reason)`` with the full reason; ``skipped`` counts
    them by kind (the reason up to its first colon).
    Subclasses (the synthetic set) may produce samples lazily by overriding
    ``__getitem__`` and ``__len__``.
    """

    def __init__(self, samples: Sequence[LayoutSample] = (), skipped: list[tuple[str, str]] | None = None,
                 description: str = "") -> None:
        self._samples = list(samples)
        self.skipped_items: list[tuple[str, str]] = list(skipped or [])
        self.description = description

    @property
    def skipped(self) -> Counter:
        return Counter(reason.split(":")[0] for _, reason in self.skipped_items)

    def __len__(self) -> int:
        return len(self._samples)

    def __getitem__(self, index):  # type: ignore[override]
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        return self._samples[index]

    def __repr__(self) -> str:
        skipped = self.skipped
        extra = f", skipped={dict(skipped)}" if skipped else ""
        return f"{type(self).__name__}({self.description or 'samples'}: {len(self)}{extra})"


class MixedSamples(SampleList):
    """Several sample sequences, each repeated a whole number of times, as one sequence.

    Lazy: item ``i`` is looked up in its part when asked for (a synthetic part renders on
    demand as before). Parts keep their order; part ``k`` with ``n_k`` samples and
    ``repeat_k`` copies holds the indices ``[start_k, start_k + repeat_k * n_k)``, copy
    ``c`` of sample ``j`` at ``start_k + c * n_k + j``.
    """

    def __init__(self, parts: Sequence[tuple[Sequence[LayoutSample], int]], description: str = "") -> None:
        self.parts = [(p, int(r)) for p, r in parts]
        for _, r in self.parts:
            if r < 1:
                raise ValueError(f"a mixed dataset's part repeat must be >= 1, got {r}")
        sizes = [len(p) * r for p, r in self.parts]
        self._starts = [sum(sizes[:k]) for k in range(len(sizes))]
        self._len = sum(sizes)
        skipped = [item for p, _ in self.parts for item in getattr(p, "skipped_items", [])]
        super().__init__((), skipped, description)
        rooms = [r for p, _ in self.parts for r in getattr(p, "appearance_rooms", ())]
        self.appearance_rooms = tuple(dict.fromkeys(rooms))  # the parts' appearance sources' rooms

    def __len__(self) -> int:
        return self._len

    def locate(self, index: int) -> tuple[int, int]:
        """``(part, index within that part)`` of item ``index``."""
        if not -self._len <= index < self._len:
            raise IndexError(f"index {index} out of range for {self._len} samples")
        index %= self._len
        k = bisect.bisect_right(self._starts, index) - 1  # the last part starting at or before: never an empty one
        return k, (index - self._starts[k]) % len(self.parts[k][0])

    def __getitem__(self, index):  # type: ignore[override]
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        k, j = self.locate(index)
        return self.parts[k][0][j]


_REPEAT = re.compile(r"^\s*(\d+)\s*\*\s*(\S.*)$")


def split_mix(spec: str) -> list[tuple[int, str]]:
    """The parts of a data spec as ``[(repeat, spec), ...]`` (one part when it is not a mix)."""
    out = []
    for part in spec.split(" + "):
        m = _REPEAT.match(part)
        repeat, sub = (int(m.group(1)), m.group(2).strip()) if m else (1, part.strip())
        if not sub:
            raise ValueError(f"data spec {spec!r}: an empty part")
        if repeat < 1:
            raise ValueError(f"data spec {spec!r}: part {part.strip()!r} repeats {repeat} times; use 1 or more")
        out.append((repeat, sub))
    return out


def open_dataset(name: str, root: str | Path | None = None, **options: Any) -> Sequence[LayoutSample]:
    """Open a dataset by name: ``"zind"``, ``"horizonnet"`` or ``"synthetic"``.

    ``root`` is the dataset folder (unused for ``synthetic``); ``options`` go to the
    loader (e.g. ``split="val"``, ``geometry="visible"``, ``n=2000, seed=0``); unknown
    options raise ``TypeError``. Returns a :class:`SampleList`.
    """
    if name == "zind":
        from u2rle.data.zind import open_zind

        return open_zind(_need_root(name, root), **options)
    if name == "horizonnet":
        from u2rle.data.horizonnet import open_horizonnet

        return open_horizonnet(_need_root(name, root), **options)
    if name == "synthetic":
        from u2rle.data.synthetic import open_synthetic

        if root is not None:
            raise TypeError("the synthetic dataset takes no root folder")
        return open_synthetic(**options)
    raise ValueError(f"unknown dataset {name!r}; choose one of {', '.join(DATASETS)}")


def _need_root(name: str, root: str | Path | None) -> Path:
    if root is None:
        raise TypeError(f"dataset {name!r} needs a root folder")
    path = Path(root).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"{path}: dataset folder for {name!r} does not exist")
    return path


def _parse_value(text: str) -> Any:
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("none", "null"):
        return None
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def parse_data_spec(spec: str) -> tuple[str, Path | None, dict[str, Any]]:
    """Parse a data spec such as ``synthetic:n=2000,seed=0`` or ``zind:/data/zind,geometry=raw``.

    Returns ``(name, root, options)``. For folder datasets the first comma-separated item
    after the colon is the folder; the rest are ``key=value`` options.
    """
    name, _, rest = spec.partition(":")
    name = name.strip()
    if name not in DATASETS:
        raise ValueError(f"data spec {spec!r}: unknown dataset {name!r}; choose one of {', '.join(DATASETS)}")
    items = [s for s in rest.split(",") if s.strip()] if rest else []
    root: Path | None = None
    if name != "synthetic":
        if not items or "=" in items[0]:
            raise ValueError(f"data spec {spec!r}: {name} needs a folder, e.g. {name}:/path/to/data")
        root = Path(items.pop(0).strip()).expanduser()
    options: dict[str, Any] = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise ValueError(f"data spec {spec!r}: option {item!r} is not key=value")
        options[key.strip()] = _parse_value(value.strip())
    return name, root, options


def open_spec(spec: str, **overrides: Any) -> Sequence[LayoutSample]:
    """Open a dataset from a data spec string, with extra options (e.g. ``split``).

    A mix (parts joined by ``" + "``, see the module docstring) opens every part with the
    same ``overrides`` and returns a :class:`MixedSamples`.
    """
    parts = split_mix(spec)
    if len(parts) > 1 or parts[0][0] > 1:
        return MixedSamples([(open_spec(sub, **overrides), r) for r, sub in parts],
                            description=" + ".join(f"{r}*{sub}" if r > 1 else sub for r, sub in parts))
    name, root, options = parse_data_spec(spec)
    options.update(overrides)
    return open_dataset(name, root, **options)
