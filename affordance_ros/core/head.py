"""The task scorers on frozen patch tokens, their Bradley-Terry loss and their file format.

The paper's head is linear, g(z) = w.z + b; a small MLP is optional. The ``neighbour`` kind
(linear, the token and its 3x3 and 5x5 means) and the ``context`` kind (linear, those and
the object terms) score a patch from more than its token
(:mod:`.head_inputs`), trained with the same loss on the same pairwise answers; the
``depth`` and ``neighbour_depth`` kinds add the patch's geometry from the frame's depth
(:mod:`.depth_inputs`) to the token / the neighbour kind's inputs, and say so in the file
(their ``inputs`` name ``depth``: :attr:`Head.needs_depth`). Every caller scores a frame with
:meth:`Head.score_features`, whatever the kind; a depth head given features without depth
raises rather than score on nothing. One head scores one
task (``graspable``, ``cut``, ...); a head file holds the heads of one or more tasks for one
backbone and preprocessing (:class:`HeadFile`), so one forward feeds every task. Files are
safetensors (never pickle) with JSON metadata naming the backbone, feature dim,
preprocessing and grid the tasks were trained with, and per task its kind, question and
training summary, so a mismatched head is refused at load, as is a file of a newer format
or with NaN or infinite weights (it would score every patch NaN: a flat map, not an error).

Format version 3: a version 2 file whose tasks may name their ``inputs`` (a task of a
context kind); the writer writes version 2 while every task scores the token alone, so such
files stay readable by older affordance.

Format version 2 (multi-task): tensors ``<task>.<parameter>`` (``cut.net.weight``), metadata
``{"format_version": 2, "backbone", "feature_dim", "mode", "input_size", "grid",
"tasks": [{"name", "question", "kind", "hidden", "training"}, ...]}`` in file order, the
first task being the one a single-scorer caller (the node's ``~/heatmap``) uses. Version 1
files (one head: tensors ``net.*``, the task fields at the top level) load as the task
``graspable``.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..errors import AffordanceError
from .atomic import atomic_path
from .backbone import Features
from .head_inputs import (
    CONTEXT_INPUTS,
    DEPTH_INPUTS,
    NEIGHBOUR_DEPTH_INPUTS,
    NEIGHBOUR_INPUTS,
    TOKEN_INPUTS,
    InputError,
    check_inputs,
    input_dim,
    needs_depth,
    projected_inputs,
)
from .tasks import DEFAULT_TASK, check_task, question_for

#: Each head kind: its network (a linear layer or an MLP) and the inputs it sees by default.
KIND_PARTS = {"linear": ("linear", TOKEN_INPUTS), "mlp": ("mlp", TOKEN_INPUTS),
              "neighbour": ("linear", NEIGHBOUR_INPUTS),
              "context": ("linear", CONTEXT_INPUTS),
              "depth": ("linear", DEPTH_INPUTS),
              "neighbour_depth": ("linear", NEIGHBOUR_DEPTH_INPUTS)}
KINDS = tuple(KIND_PARTS)
METADATA_KEY = "affordance"
FORMAT_VERSION = 3
#: The version written when every task scores the token alone (what readers before the
#: context kinds read).
TOKEN_FORMAT_VERSION = 2
#: HeadInfo fields every task of one file shares (one backbone, one preprocessing).
SHARED_FIELDS = ("backbone", "feature_dim", "mode", "input_size", "grid")
#: The HeadInfo fields of one task entry in a version 2 file (besides its ``name``).
TASK_FIELDS = ("question", "kind", "hidden", "training", "inputs")


class HeadError(AffordanceError, ValueError):
    """A head file that cannot be used; the message names the file and the reason."""


@dataclass
class HeadInfo:
    """What one task's head was trained on; stored beside the weights. An empty
    ``question`` is the task's own (:func:`tasks.question_for`)."""

    backbone: str
    feature_dim: int
    kind: str = "linear"
    hidden: int = 0
    mode: str = "crop"
    input_size: int = 224
    grid: tuple[int, int] = (16, 16)
    training: dict = field(default_factory=dict)
    task: str = DEFAULT_TASK
    question: str = ""
    inputs: tuple[str, ...] = ()   # empty: the kind's (:data:`KIND_PARTS`)

    def __post_init__(self) -> None:
        try:
            check_task(self.task)
        except ValueError as exc:
            raise HeadError(str(exc)) from None
        self.question = self.question or question_for(self.task)
        if not self.inputs and self.kind in KIND_PARTS:
            self.inputs = KIND_PARTS[self.kind][1]
        self.inputs = tuple(self.inputs) if isinstance(self.inputs, (list, tuple)) \
            else self.inputs

    def check(self) -> None:
        """ValueError for a metadata value no head can have (read from a file)."""
        for name, least in (("feature_dim", 1), ("hidden", 0)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < least:
                raise ValueError(f"{name} must be an integer >= {least}, got {value!r}")
        if not isinstance(self.question, str) or not isinstance(self.training, dict):
            raise ValueError(f"task {self.task!r}: question must be text, training an object")
        if not isinstance(self.inputs, tuple) or not all(isinstance(n, str)
                                                         for n in self.inputs):
            raise ValueError(f"task {self.task!r}: inputs must be a list of names")
        if self.kind in KIND_PARTS:   # an unknown kind is ScoringHead's to name
            check_inputs(self.inputs)


def kind_inputs(kind: str) -> tuple[str, ...]:
    """The inputs a head of ``kind`` sees (a HeadError for an unknown kind)."""
    if kind not in KIND_PARTS:
        raise HeadError(f"head kind must be one of {KINDS}, got {kind!r}")
    return KIND_PARTS[kind][1]


class ScoringHead(nn.Module):
    """g(x): one scalar score per patch from its inputs x (:mod:`.head_inputs`; the token
    alone for the paper's kinds). ``feature_dim`` is the backbone's token dim D."""

    def __init__(self, feature_dim: int, kind: str = "linear", hidden: int = 0,
                 inputs: tuple[str, ...] | None = None) -> None:
        super().__init__()
        net = KIND_PARTS.get(kind, (None,))[0]
        if net is None:
            raise HeadError(f"head kind must be one of {KINDS}, got {kind!r}")
        if net == "mlp" and hidden <= 0:
            raise HeadError(f"an {kind} head needs hidden > 0")
        try:
            self.inputs = check_inputs(inputs or kind_inputs(kind))
        except InputError as exc:
            raise HeadError(str(exc)) from None
        if self.inputs != kind_inputs(kind):   # one kind, one set of inputs
            raise HeadError(f"a {kind} head sees {', '.join(kind_inputs(kind))}, not "
                            f"{', '.join(self.inputs)}")
        self.kind = kind
        self.feature_dim = feature_dim
        self.input_dim = input_dim(self.inputs, feature_dim)
        self.hidden = hidden if net == "mlp" else 0
        if net == "linear":
            self.net = nn.Linear(self.input_dim, 1)
        else:
            self.net = nn.Sequential(nn.Linear(self.input_dim, hidden), nn.GELU(),
                                     nn.Linear(hidden, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).squeeze(-1)

    @torch.inference_mode()
    def score(self, x: np.ndarray) -> np.ndarray:
        """Scores for inputs of shape (..., input_dim) (the tokens, (..., D), for the
        paper's kinds) as float32 of shape (...). A linear head is one matrix-vector
        product in numpy: in torch it is an OpenMP region that, on cores busy with other
        work, waits milliseconds for its second thread (``bench/task_cost.py``)."""
        if x.shape[-1] != self.input_dim:
            what = "tokens" if self.inputs == TOKEN_INPUTS else f"inputs ({', '.join(self.inputs)})"
            raise HeadError(f"{self.kind} head expects {self.input_dim}-d {what}, got "
                            f"{x.shape[-1]}")
        x = np.asarray(x, np.float32)
        if isinstance(self.net, nn.Linear):
            weight = self.net.weight.detach().numpy()[0]
            return x @ weight + self.net.bias.detach().numpy()[0]
        return self(torch.from_numpy(np.ascontiguousarray(x))).numpy()

    @torch.inference_mode()
    def score_features(self, features: Features) -> np.ndarray:
        """The (rows, cols) scores of one frame's patches, from the inputs this head sees:
        :meth:`score` of :func:`head_inputs.patch_inputs`, to float rounding, but through
        :func:`head_inputs.projected_inputs` (the linear layer applied part by part), a
        tenth of the work (``bench/head_cost.py``). Only linear kinds see more than the
        token: an MLP on the context inputs missed the 2 ms a frame on these cores and lost
        the cross-validation (docs/benchmarks.md)."""
        if self.inputs == TOKEN_INPUTS:
            return self.score(features.tokens)
        return projected_inputs(features, self.inputs, self.net.weight.detach().numpy()
                                )[..., 0] + self.net.bias.detach().numpy()[0]


def bt_loss(score_i: torch.Tensor, score_j: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """Bradley-Terry loss, mean of -log sigmoid(g_w - g_l); label 1 = patch i preferred."""
    sign = label.float() * 2 - 1
    return nn.functional.softplus(-sign * (score_i - score_j)).mean()


@dataclass
class Head:
    """One task's scoring head with its metadata; ``source`` is where it was loaded from."""

    module: ScoringHead
    info: HeadInfo
    source: str = ""

    @property
    def task(self) -> str:
        return self.info.task

    @property
    def needs_depth(self) -> bool:
        """Whether it scores only frames with depth (its inputs name ``depth``)."""
        return needs_depth(self.module.inputs)

    def score(self, x: np.ndarray) -> np.ndarray:
        """Scores of head inputs already built (tokens, for the paper's kinds)."""
        return self.module.score(x)

    def score_features(self, features: Features) -> np.ndarray:
        """The (rows, cols) scores of one frame: what every frame path calls."""
        return self.module.score_features(features)

    def check_compatible(self, backbone_spec: str, feature_dim: int) -> None:
        """Refuse a head trained on another backbone or feature size, naming both."""
        where = self.source or "head"
        if self.info.feature_dim != feature_dim:
            raise HeadError(f"{where}: head has feature dim {self.info.feature_dim} but backbone "
                            f"{backbone_spec!r} gives {feature_dim}")
        if self.info.backbone != backbone_spec:
            raise HeadError(f"{where}: head was trained on backbone {self.info.backbone!r}, "
                            f"not {backbone_spec!r}")

    def preprocessing_differs(self, mode: str, input_size: int) -> bool:
        return (self.info.mode, self.info.input_size) != (mode, input_size)


class HeadFile:
    """The task heads of one head file, in file order: one backbone, one preprocessing.

    The first task is the main one (what a caller that wants one scorer gets). Immutable:
    :meth:`with_task` and :meth:`select` return new ones, so a pipeline swaps a whole file
    with one assignment.
    """

    def __init__(self, heads: Iterable[Head], source: str = "") -> None:
        heads = list(heads)
        where = f"{source}: " if source else ""
        if not heads:
            raise HeadError(f"{where}a head file needs at least one task")
        self._heads: dict[str, Head] = {}
        self.source = source
        for head in heads:
            if head.task in self._heads:
                raise HeadError(f"{where}task {head.task!r} appears twice")
            _check_shared(heads[0].info, head.task,
                          {name: getattr(head.info, name) for name in SHARED_FIELDS}, where)
            self._heads[head.task] = head

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(self._heads)

    @property
    def first(self) -> Head:
        return next(iter(self._heads.values()))

    @property
    def info(self) -> HeadInfo:
        """The main task's metadata (its shared fields are every task's)."""
        return self.first.info

    def __iter__(self) -> Iterator[Head]:
        return iter(self._heads.values())

    def __len__(self) -> int:
        return len(self._heads)

    def needs_depth(self, tasks: Iterable[str] | None = None) -> bool:
        """Whether the head of any of ``tasks`` (None: every task) needs the frame's
        depth."""
        wanted = self.tasks if tasks is None else set(tasks)
        return any(head.needs_depth for head in self if head.task in wanted)

    def head(self, task: str) -> Head:
        """The head of ``task``; a HeadError naming the file and its tasks if it has none."""
        if task not in self._heads:
            raise HeadError(f"{self.source or 'head file'}: no task {task!r} (its tasks: "
                            f"{', '.join(self._heads)})")
        return self._heads[task]

    def select(self, tasks: Sequence[str]) -> HeadFile:
        """Only ``tasks``, in that order (the first becomes the main task)."""
        return HeadFile([self.head(task) for task in tasks], self.source)

    def with_task(self, head: Head) -> HeadFile:
        """This file with ``head``'s task replaced in place, or added last; the other heads
        are the same objects, so a save writes their tensors and metadata unchanged."""
        heads = [head if h.task == head.task else h for h in self]
        if head.task not in self._heads:
            heads.append(head)
        return HeadFile(heads, self.source)

    def check_fits(self, task: str, **shared: object) -> None:
        """Refuse, naming the file, a head of ``task`` whose shared fields (backbone, mode,
        input_size, grid, feature_dim: those given) are not this file's; before training
        into it, so a mismatch fails before the work."""
        _check_shared(self.info, task, shared, f"{self.source}: " if self.source else "")

    def check_compatible(self, backbone_spec: str, feature_dim: int) -> None:
        self.first.check_compatible(backbone_spec, feature_dim)

    def preprocessing_differs(self, mode: str, input_size: int) -> bool:
        return self.first.preprocessing_differs(mode, input_size)


def _check_shared(first: HeadInfo, task: str, values: Mapping[str, object],
                  where: str) -> None:
    for name, value in values.items():
        theirs = getattr(first, name)
        if _shared(value) != _shared(theirs):
            raise HeadError(f"{where}task {task!r} has {name} {value!r}, task {first.task!r} "
                            f"has {theirs!r} (one file, one backbone and preprocessing)")


def _shared(value: object) -> object:
    return tuple(value) if isinstance(value, (list, tuple)) else value


def check_finite(tensors: Mapping[str, torch.Tensor], where: str | Path) -> None:
    """A one-line HeadError naming ``where`` and the first tensor with NaN or infinite
    values: such a head scores every patch NaN, a flat map rather than an error."""
    bad = {name: int((~torch.isfinite(t)).sum()) for name, t in tensors.items()
           if t.is_floating_point() and not torch.isfinite(t).all()}
    if bad:
        name, count = next(iter(bad.items()))
        more = f" (and {len(bad) - 1} more tensor(s))" if len(bad) > 1 else ""
        raise HeadError(f"{where}: tensor {name!r} has {count} NaN or infinite value(s) of "
                        f"{tensors[name].numel()}{more}")


def _metadata(heads: HeadFile) -> str:
    """The version 2 metadata of a head file (see the module text)."""
    info = heads.info
    shared = {name: getattr(info, name) for name in SHARED_FIELDS}
    context = any(head.info.inputs != TOKEN_INPUTS for head in heads)
    fields = TASK_FIELDS if context else tuple(n for n in TASK_FIELDS if n != "inputs")
    tasks = [{"name": head.task, **{name: getattr(head.info, name)
                                    for name in fields}} for head in heads]
    return json.dumps({**shared, "grid": list(info.grid), "tasks": tasks,
                       "format_version": FORMAT_VERSION if context else TOKEN_FORMAT_VERSION},
                      sort_keys=True)


def save_heads(heads: HeadFile, path: str | Path) -> Path:
    """Write every task's weights + the metadata atomically (temp file in the same
    directory, then rename); weights that :func:`load_heads` would refuse (NaN, inf) are
    refused here already."""
    from safetensors.torch import save_file

    path = Path(path)
    tensors = {f"{head.task}.{name}": value.detach().contiguous().cpu()
               for head in heads for name, value in head.module.state_dict().items()}
    check_finite(tensors, path)
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={METADATA_KEY: _metadata(heads)})
    return path


def save_head(head: Head, path: str | Path) -> Path:
    """A head file of this one task (replacing any file at ``path``; :func:`add_task` keeps
    the other tasks of an existing file)."""
    return save_heads(HeadFile([head]), path)


def add_task(path: str | Path, head: Head) -> HeadFile:
    """Add ``head``'s task to the head file at ``path`` (or replace that task there), the
    other tasks bit-identical; a new file when there is none. A file of another backbone or
    preprocessing is refused, naming both, and left as it is."""
    path = Path(path)
    if not path.exists():
        heads = HeadFile([head], str(path))
    else:
        existing = load_heads(path)
        try:
            heads = existing.with_task(head)
        except HeadError as exc:
            raise HeadError(f"cannot add task {head.task!r} to {exc}") from None
    save_heads(heads, path)
    return load_heads(path)


def _task_entries(meta: object) -> tuple[int, dict, list[tuple[str, dict, str]]]:
    """(format version, shared fields, [(task, task fields, tensor prefix)]) of a file's
    metadata object; ValueError or TypeError for a malformed one."""
    if not isinstance(meta, dict):
        raise ValueError("metadata is not a JSON object")
    data = dict(meta)
    version = data.pop("format_version", 1)
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise ValueError(f"format_version must be an integer >= 1, got {version!r}")
    if version > FORMAT_VERSION:
        raise HeadError(f"head format version {version} is newer than this affordance "
                        f"reads ({FORMAT_VERSION}); update affordance to use it")
    if version == 1:   # one head, its fields at the top level, tensors net.*
        shared = {k: data.pop(k) for k in SHARED_FIELDS if k in data}
        return version, shared, [(DEFAULT_TASK, data, "")]
    tasks = data.pop("tasks", None)
    if not isinstance(tasks, list) or not tasks or \
            not all(isinstance(t, dict) and "name" in t for t in tasks):
        raise ValueError("tasks must be a non-empty list of objects with a name")
    entries = []
    for task in tasks:
        fields_ = dict(task)
        name = check_task(fields_.pop("name"), "task name")
        entries.append((name, fields_, f"{name}."))
    return version, data, entries


def load_heads(path: str | Path, tasks: Sequence[str] = ()) -> HeadFile:
    """Read a head file: ``tasks`` in that order (empty: every task), as the node runs them
    at start and after a hot swap; any problem, a task the file lacks included, is a
    one-line HeadError naming the file."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if path.is_dir():
        raise HeadError(f"{path}: is a directory, not a head file")
    if not path.is_file():
        raise HeadError(f"{path}: no such head file")
    try:
        with safe_open(str(path), framework="pt") as handle:
            meta = handle.metadata() or {}
            tensors = {k: handle.get_tensor(k) for k in handle.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise HeadError(f"{path}: not a safetensors head file ({exc})".splitlines()[0]) from exc
    if METADATA_KEY not in meta:
        raise HeadError(f"{path}: safetensors file has no '{METADATA_KEY}' metadata")
    try:
        _, shared, entries = _task_entries(json.loads(meta[METADATA_KEY]))
        if "grid" in shared:
            shared["grid"] = tuple(shared["grid"])
        infos = []
        for task, task_fields, _ in entries:
            unknown = set(task_fields) - set(TASK_FIELDS)
            if unknown:
                raise ValueError(f"task {task!r}: unknown field(s) {', '.join(sorted(unknown))}")
            info = HeadInfo(**shared, **task_fields, task=task)
            info.check()
            infos.append(info)
    except HeadError as exc:
        raise HeadError(f"{path}: {exc}") from exc
    except (ValueError, TypeError) as exc:
        raise HeadError(f"{path}: unreadable head metadata ({exc})") from exc
    claimed = {name for name in tensors for _, _, prefix in entries if name.startswith(prefix)}
    if set(tensors) - claimed:
        stray = sorted(set(tensors) - claimed)
        raise HeadError(f"{path}: tensor {stray[0]!r} belongs to no task of the file")
    heads = []
    for info, (_, _, prefix) in zip(infos, entries, strict=True):
        own = {name[len(prefix):]: t for name, t in tensors.items() if name.startswith(prefix)}
        where = f"{path}" if not prefix else f"{path}: task {info.task!r}"
        try:
            module = ScoringHead(info.feature_dim, info.kind, info.hidden, info.inputs)
        except HeadError as exc:
            raise HeadError(f"{path}: {exc}") from exc
        try:
            module.load_state_dict(own)
        except RuntimeError as exc:
            raise HeadError(f"{where}: weights do not match a {info.kind} head of dim "
                            f"{info.feature_dim} (inputs {', '.join(info.inputs)})") from exc
        heads.append(Head(module.eval(), info, str(path)))
    check_finite(tensors, path)
    found = HeadFile(heads, str(path))
    return found.select(tasks) if tasks else found


def load_head(path: str | Path, task: str | None = None) -> Head:
    """One task's head of a head file (the first task unless ``task`` is given)."""
    heads = load_heads(path)
    return heads.first if task is None else heads.head(task)
