"""Parameter defaults (from ``config/affordance.yaml``) and their descriptions and ranges.

The YAML file is the one source of default values; the node declares each parameter with
the description and range below, and the CLI uses the same values as option defaults.
"""

from __future__ import annotations

import functools
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import yaml

from .errors import AffordanceError

NODE_NAME = "affordance"
CONFIG_NAME = "affordance.yaml"


class ConfigError(AffordanceError, ValueError):
    """A parameters file that is missing or malformed."""


_KIND_NAMES = {str: "a string", int: "an integer", float: "a number", bool: "true or false"}


@dataclass(frozen=True)
class ParamSpec:
    """How a parameter is described to ROS: text, type, numeric range, allowed choices. The
    type is stated, not taken from the YAML value, so ``depth_slop: 0`` stays a float."""

    description: str
    low: float | None = None
    high: float | None = None
    step: float = 0.0
    choices: tuple[str, ...] = ()
    read_only: bool = False
    kind: type = str

    def check(self, value: object) -> object:
        """``value`` as this parameter's type; ValueError saying what is wrong with it."""
        if self.kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if type(value) is not self.kind:
            raise ValueError(f"{value!r} is not {_KIND_NAMES[self.kind]}")
        if self.choices and value not in self.choices:
            raise ValueError(f"{value!r} is not one of {', '.join(self.choices)}")
        if self.low is not None and not self.low <= value <= self.high:
            raise ValueError(f"{value!r} is outside {self.low:g} .. {self.high:g}")
        if self.kind is int and self.step > 1 and (value - self.low) % self.step:
            raise ValueError(f"{value!r} is not {self.low:g} + a multiple of {self.step:g}")
        return value


PARAMETERS: dict[str, ParamSpec] = {
    "autostart": ParamSpec("Configure and activate the lifecycle node at start; false = stay "
                           "unconfigured until a lifecycle manager (~/change_state) says",
                           read_only=True, kind=bool),
    "backbone": ParamSpec("DINOv2 spec: 'embedded' (offline ViT-S/14), a Hugging Face id such "
                          "as facebook/dinov2-base, or a local HF directory", read_only=True),
    "head": ParamSpec("Path of a safetensors preference head; empty = the shipped head "
                      "(UMD-i graspable, for the embedded backbone; on another backbone the "
                      "baseline, warned); baseline = the DINO feature-norm baseline. "
                      "Settable at run time (validated hot swap)"),
    "tasks": ParamSpec("Tasks of the head file to score, comma-separated, the main one "
                       "first (~/heatmap, ~/top_k); each also gets ~/<task>/heatmap and "
                       "~/<task>/top_k; empty = all", read_only=True),
    "device": ParamSpec("Inference device: auto, cpu, cuda or cuda:N", read_only=True),
    "engine": ParamSpec("Where the backbone forward runs: torch, onnxruntime (an ONNX graph "
                        "exported once into the cache), or auto (chosen with dtype=auto: "
                        "bfloat16 on torch where native, else int8 on onnxruntime where its "
                        "fidelity probe passes, else float32 on torch)",
                        choices=("auto", "torch", "onnxruntime"), read_only=True),
    "dtype": ParamSpec("Backbone precision (int8: onnxruntime only; bfloat16, float16: torch "
                       "only)", choices=("auto", "float32", "bfloat16", "float16", "int8"),
                       read_only=True),
    "model_workers": ParamSpec("Model worker threads, each forwarding its own frame on its "
                               "share of the CPU cores; 0 = auto (2 on a CPU with a bfloat16 "
                               "forward, else 1)", 0, 16, 1, read_only=True, kind=int),
    "mode": ParamSpec("Preprocessing: full (whole frame resized) or crop (paper)",
                      choices=("full", "crop"), read_only=True),
    "input_size": ParamSpec("Model input side in pixels, multiple of 14", 112, 1120, 14,
                            read_only=True, kind=int),
    "top_k": ParamSpec("Number of grasp points per frame", 1, 100, 1, kind=int),
    "min_separation": ParamSpec("Minimum distance between picks in pixels (0 = none)", 0.0,
                                1000.0, kind=float),
    "refine_radius": ParamSpec("Edge-aware refinement of the heatmap (guided filter on the "
                               "frame) before picking: box radius in patch cells, 0 = off",
                               0.0, 8.0, kind=float),
    "gripper_max_width": ParamSpec("Widest opening of the parallel-jaw gripper (m): grasp "
                                   "widths are clipped to it", 0.005, 1.0, kind=float),
    "grasp_margin": ParamSpec("Added to each grasp's measured width (m, both fingers "
                              "together) so the fingers clear the surface", 0.0, 0.1,
                              kind=float),
    **{f"gripper_{part}": ParamSpec(
        f"Gripper model {text} (m): each 3D grasp is checked against the depth with it "
        "(core/collision.py)", 0.0 if part == "palm_depth" else 0.001, 0.5, kind=float)
       for part, text in (("finger_width", "finger's extent across the closing direction"),
                          ("finger_thickness", "finger's extent along the closing direction"),
                          ("finger_length", "finger's extent along the approach"),
                          ("palm_width", "palm's extent along the closing direction"),
                          ("palm_thickness", "palm's extent across the closing direction"),
                          ("palm_depth", "palm's extent along the approach, behind the "
                           "fingers"))},
    "grasp_depth": ParamSpec("How far beyond a grasp's origin (where the approach meets the "
                             "part) the fingertips reach (m), less where they would come "
                             "within 3 mm of the support plane", 0.0, 0.2, kind=float),
    "grasp_standoff": ParamSpec("The approach is checked for collisions from this far back "
                                "along it (m)", 0.0, 0.5, kind=float),
    "depth_min": ParamSpec("Nearest depth (m) counted as valid: a nearer pixel counts as no "
                           "depth (inside a sensor's minimum range it is noise)", 0.0, 1.0,
                           kind=float),
    "depth_max": ParamSpec("Farthest depth (m) counted as valid: a farther pixel counts as no "
                           "depth (16UC1 65535 is several drivers' 'invalid'), so no grasp "
                           "is placed there", 1.0, 100.0, kind=float),
    "publish_overlay": ParamSpec("Publish ~/overlay (only computed while subscribed)", kind=bool),
    "overlay_alpha": ParamSpec("Heatmap weight in the overlay", 0.0, 1.0, kind=float),
    "image_reliability": ParamSpec(
        "QoS reliability of the image, depth and camera_info subscriptions; auto = each "
        "subscribes once its topic has publishers, reliable if they all are, else best-effort",
        choices=("auto", "best_effort", "reliable"), read_only=True),
    "use_compressed": ParamSpec("Subscribe to image/compressed (jpeg/png) instead of image",
                                read_only=True, kind=bool),
    "use_depth": ParamSpec("Subscribe to depth and camera_info, deproject top-K to 3D",
                           read_only=True, kind=bool),
    "depth_slop": ParamSpec("Max stamp difference between colour and depth frames (s)", 0.0,
                            10.0, kind=float),
    "max_pixels": ParamSpec("Reject frames with more pixels than this", 1, 1 << 28, 1, kind=int),
    "diagnostics_period": ParamSpec("Seconds between /diagnostics messages", 0.1, 60.0,
                                    read_only=True, kind=float),
    "snapshot_dir": ParamSpec("Data directory that ~/snapshot writes the newest frame into "
                              "(created if missing); empty = ~/snapshot refuses"),
    "snapshot_object_id": ParamSpec("Object (<category>_<id>) each ~/snapshot adds its frame "
                                    "to, as the next view"),
    "snapshot_split": ParamSpec("Split of a new ~/snapshot object; an object there already "
                                "keeps its own, and another is refused",
                                choices=("train", "eval")),
}


def config_file(name: str) -> Path:
    """The installed (ament share or pip prefix) or source-tree ``config/<name>``."""
    candidates = [Path(__file__).resolve().parents[1] / "config" / name,
                  Path(sys.prefix) / "share" / "affordance" / "config" / name]
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.insert(0, Path(get_package_share_directory("affordance")) / "config" / name)
    except Exception:
        pass
    for path in candidates:
        if path.is_file():
            return path
    raise ConfigError(f"{name} not found; looked in: {', '.join(map(str, candidates))}")


def default_config_path() -> Path:
    """The installed or source-tree ``affordance.yaml``."""
    return config_file(CONFIG_NAME)


def yaml_text(value: object) -> str:
    """A parameter value as it is written in ``affordance.yaml`` and after ``-p NAME:=``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return '""' if value == "" else str(value)


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:g}"


def parameters_help(defaults: dict) -> str:
    """Every node parameter with its default, range or choices, whether it can be set at run
    time, and what it does: the ``--help`` of ``affordance node`` and ``ros2 run``."""
    lines = ["parameters (--ros-args -p NAME:=VALUE; defaults from config/affordance.yaml):"]
    for name, spec in PARAMETERS.items():
        facts = [f"default {yaml_text(defaults[name])}"]
        if spec.choices:
            facts.append("one of " + ", ".join(spec.choices))
        elif spec.low is not None:
            step = f", step {_number(spec.step)}" if spec.step > 1 else ""
            facts.append(f"{_number(spec.low)} .. {_number(spec.high)}{step}")
        facts.append("read-only" if spec.read_only else "settable at run time")
        lines += [f"  {name}  ({'; '.join(facts)})",
                  textwrap.fill(spec.description, 88, initial_indent=" " * 6,
                                subsequent_indent=" " * 6)]
    return "\n".join(lines)


def load_defaults(path: str | Path | None = None) -> dict:
    """The ``/affordance: ros__parameters:`` mapping of a parameters file, checked against
    :data:`PARAMETERS`."""
    path = Path(path) if path else default_config_path()
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: cannot read parameters ({exc})".splitlines()[0]) from exc
    try:
        params = dict(data[f"/{NODE_NAME}"]["ros__parameters"])
    except (KeyError, TypeError) as exc:
        raise ConfigError(f"{path}: expected '/{NODE_NAME}: ros__parameters:'") from exc
    unknown = sorted(set(params) - set(PARAMETERS))
    missing = sorted(set(PARAMETERS) - set(params))
    if unknown or missing:
        raise ConfigError(f"{path}: unknown parameters {unknown}, missing {missing}")
    checked = {}
    for name, spec in PARAMETERS.items():
        try:
            checked[name] = spec.check(params[name])
        except ValueError as exc:
            raise ConfigError(f"{path}: parameter {name}: {exc}") from None
    return checked


@functools.lru_cache(maxsize=1)
def _installed_defaults() -> dict:
    return load_defaults()


def configured(name: str) -> object:
    """Parameter ``name``'s default in the installed ``affordance.yaml`` (read once): what
    code that is given no settings (a ``Pipeline`` built by hand, a benchmark) runs with."""
    return _installed_defaults()[name]
