"""Task names and the question a rater is asked for each task.

A head file holds one scoring head per task (``graspable``, ``cut``, ...), all on one
backbone; a data directory holds the labels and preferences of one task. A task name must
be usable as a ROS name part (the node publishes ``~/<task>/heatmap``) and as a safetensors
tensor prefix, so it is lower-case letters, digits and ``_``, starting with a letter.
"""

from __future__ import annotations

import re

#: The task of every head file and data directory from before tasks existed.
DEFAULT_TASK = "graspable"
#: The question the collector asks for each known task ("patch 1 or patch 2?").
QUESTIONS = {
    "graspable": "Which patch looks more graspable?",
    "grasp": "Which region looks better to grasp?",
    "cut": "Which region looks better to cut with?",
    "scoop": "Which region looks better to scoop with?",
    "contain": "Which region looks better to hold contents?",
    "pound": "Which region looks better to pound with?",
    "support": "Which region looks better to set something on?",
    "wrap_grasp": "Which region looks better to wrap a hand around?",
}
MAX_NAME = 64
_NAME = re.compile(r"[a-z][a-z0-9_]*")


def check_task(name: object, what: str = "task") -> str:
    """``name`` if it is a valid task name, else a ValueError naming ``what``."""
    if not isinstance(name, str) or not _NAME.fullmatch(name) or len(name) > MAX_NAME:
        raise ValueError(f"{what} {name!r} is not a task name (lower-case letters, digits "
                         f"and '_', starting with a letter, at most {MAX_NAME} characters)")
    return name


def question_for(task: str) -> str:
    """The question of a known task; other tasks get one built from their name."""
    return QUESTIONS.get(task, f"Which region looks better for {task.replace('_', ' ')}?")
