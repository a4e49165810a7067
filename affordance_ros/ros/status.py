"""The node's ``/diagnostics`` status: one diagnostic_msgs/DiagnosticStatus, named
``<node>: frames``, from the node's state, a period's figures
(:class:`~.diagnostics.PeriodFigures`) and its setup (backbone, workers, head, image QoS).

Kept out of the node so the level and message rules read (and are tested) on their own;
nothing here creates a ROS entity.
"""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from ..core.pipeline import Pipeline
from .diagnostics import PeriodFigures
from .workers import WorkerPlan


def _key_values(values: list[tuple[str, str]]) -> list[KeyValue]:
    return [KeyValue(key=k, value=v) for k, v in values]


def unloaded_status(name: str, state: str, last_failure: str) -> DiagnosticStatus:
    """No model loaded (unconfigured, or a configure failed): the state, and why (an error
    when the last transition failed)."""
    values = [("state", state)]
    if last_failure:
        values.append(("last failure", last_failure))
    return DiagnosticStatus(
        level=DiagnosticStatus.ERROR if last_failure else DiagnosticStatus.OK,
        name=name, message=last_failure or f"{state}: no model loaded",
        values=_key_values(values))


def frames_status(name: str, state: str, last_failure: str, figures: PeriodFigures,
                  pipeline: Pipeline, workers: WorkerPlan, image_qos: str,
                  image_publishers: int) -> DiagnosticStatus:
    """Configured: the state, the period's figures and the setup; a warning while active
    when frames come in and none go out."""
    backbone = pipeline.backbone
    values = [("state", state)]
    if last_failure:
        values.append(("last failure", last_failure))
    values += [*figures.as_pairs(),
               ("device", str(backbone.device)), ("dtype", backbone.dtype_name),
               ("engine", backbone.engine_name),
               ("engine probe", backbone.probe.describe() if backbone.probe else "not run"),
               ("model workers", str(workers.workers)),
               ("torch threads", str(workers.threads)),
               ("backbone", backbone.spec),
               ("preprocessing", f"{backbone.mode} {backbone.input_size}px"),
               ("head", pipeline.scorer_name()),
               ("image QoS", image_qos),
               # Matched on the node's side: a best-effort frame sent before its writer
               # is matched here is dropped by the middleware without a lost-frame event.
               ("image publishers", str(image_publishers))]
    level = DiagnosticStatus.OK if figures.output_hz > 0 or figures.input_hz == 0 \
        or state != "active" else DiagnosticStatus.WARN
    message = (f"{figures.output_hz:.1f} Hz out of {figures.input_hz:.1f} Hz in, "
               f"{figures.dropped} dropped, {figures.rejected} rejected")
    if state != "active":
        message = f"inactive: no frames forwarded; {message}"
    return DiagnosticStatus(level=level, name=name, hardware_id=str(backbone.device),
                            message=message, values=_key_values(values))
