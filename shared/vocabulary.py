"""The gesture vocabulary: the one place that spells Skyhand's labels.

A recogniser reads a hand as one of ``GESTURES`` (``OTHER`` for a hand that shows none of the commands), or reports
``NO_HAND`` for a frame without a hand. ``OTHER`` and ``NO_HAND`` never act (``NON_COMMANDS``); the gesture map
decides what the others do (services/commander/gesture_map.yaml).
"""

from __future__ import annotations

from typing import Final

OTHER: Final = "other"  # a real hand shape that is none of the commands: the rejection class
NO_HAND: Final = "none"  # a frame in which no hand was found
UNCLEAR: Final = "unclear"  # the commander's name for a frame read below its confidence floor

POINT_LEFT: Final = "point_left_user"  # pointing to the operator's own left
POINT_RIGHT: Final = "point_right_user"
SIDEWAYS_POINTING: Final[tuple[str, ...]] = (POINT_LEFT, POINT_RIGHT)

# The classifiers' output vocabulary, in model output order.
GESTURES: Final[tuple[str, ...]] = (
    "open_palm", "fist", "thumbs_up", "thumbs_down", "pointing_up", "victory", POINT_LEFT, POINT_RIGHT, OTHER,
)
COMMAND_GESTURES: Final[tuple[str, ...]] = tuple(g for g in GESTURES if g != OTHER)
# What photos can teach: HaGRID has no sideways pointing.
PHOTO_GESTURES: Final[tuple[str, ...]] = tuple(g for g in GESTURES if g not in SIDEWAYS_POINTING)
POINTING: Final[frozenset[str]] = frozenset({"pointing_up", POINT_LEFT, POINT_RIGHT})
NON_COMMANDS: Final[frozenset[str]] = frozenset({OTHER, NO_HAND})
# The hand shape each command is read from: the three pointing directions are one shape, as are the two thumbs.
COMMAND_SHAPE: Final[dict[str, str]] = {
    "open_palm": "palm", "fist": "fist", "thumbs_up": "thumb", "thumbs_down": "thumb", "pointing_up": "point",
    POINT_LEFT: "point", POINT_RIGHT: "point", "victory": "victory",
}
# Shown only with the palm towards the camera: the back of a victory sign (HaGRID peace_inverted) is not a command.
FRONT_ONLY: Final[frozenset[str]] = frozenset({"victory"})

# HaGRID class folders (the data README's evaluation mapping): every class not listed is OTHER.
HAGRID_TO_GESTURE: Final[dict[str, str]] = {
    "palm": "open_palm",
    "stop": "open_palm",
    "fist": "fist",
    "like": "thumbs_up",
    "dislike": "thumbs_down",
    "one": "pointing_up",
    "peace": "victory",
}
# The HaGRID classes a simulated operator shows for OTHER: real hand shapes that are none of the commands.
HAGRID_OTHER_SHOWN: Final[tuple[str, ...]] = ("call", "ok", "rock", "mute")


def gesture_of_hagrid(name: str) -> str:
    """HaGRID class folder name → gesture (unknown names, ``none``, ``no_gesture`` → OTHER)."""
    return HAGRID_TO_GESTURE.get(name, OTHER)


def hagrid_classes(gesture: str) -> tuple[str, ...]:
    """The HaGRID classes whose photos show ``gesture`` (sideways pointing: ``one``, to be turned by 90°)."""
    if gesture == OTHER:
        return HAGRID_OTHER_SHOWN
    if gesture in SIDEWAYS_POINTING:
        return ("one",)
    classes = tuple(name for name, label in HAGRID_TO_GESTURE.items() if label == gesture)
    if not classes:
        raise KeyError(f"unknown gesture {gesture!r}; known: {', '.join(GESTURES)}")
    return classes


def acts(gesture: str) -> bool:
    """Whether a reading can ever become a command (the gesture map may still leave it unmapped)."""
    return gesture not in NON_COMMANDS
