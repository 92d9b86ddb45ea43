"""Argument types of the `auro` commands: argparse `type=` functions that raise
ArgumentTypeError with the reason, so bad values are refused before anything starts."""

from __future__ import annotations

import argparse
import math
import re

from bus_schema.world import MAX_ROBOTS

CAMERAS = ("fast", "render")


def _items(text: str, what: str) -> list[str]:
    parts = [p.strip() for p in text.split(",")]
    if not text.strip() or any(not p for p in parts):
        raise argparse.ArgumentTypeError(f"must be a comma-separated list of {what} such as 1,2,3, got {text!r}")
    if len(set(parts)) != len(parts):
        raise argparse.ArgumentTypeError(f"lists {what} more than once: {text!r}")
    return parts


def robot_list(text: str) -> list[int]:
    values = []
    for part in _items(text, "fleet sizes"):
        try:
            value = int(part)
        except ValueError:
            raise argparse.ArgumentTypeError(f"fleet sizes must be whole numbers 1..{MAX_ROBOTS}, got {part!r}") from None
        if not 1 <= value <= MAX_ROBOTS:
            raise argparse.ArgumentTypeError(f"fleet sizes must be 1..{MAX_ROBOTS}, got {value}")
        values.append(value)
    return values


def seed_list(text: str) -> list[int]:
    values = []
    for part in _items(text, "seeds"):
        try:
            values.append(int(part))
        except ValueError:
            raise argparse.ArgumentTypeError(f"seeds must be whole numbers, got {part!r}") from None
    return values


def camera_list(text: str) -> list[str]:
    parts = _items(text, "camera modes")
    for part in parts:
        if part not in CAMERAS:
            raise argparse.ArgumentTypeError(f"camera modes are {', '.join(CAMERAS)}; got {part!r}")
    return parts


def word(text: str) -> str:
    """One word of 1 to 32 letters, digits, _ or - (a strategy, host or file stem name)."""
    if not re.match(r"^[A-Za-z0-9_\-]{1,32}$", text):
        raise argparse.ArgumentTypeError(f"must be one word of letters, digits, _ or -, got {text!r}")
    return text


def word_list(text: str) -> list[str]:
    """Strategy names; whether each is installed is checked by the command (it knows the registry)."""
    return _items(text, "strategies")


def count(low: int, high: int) -> argparse._ActionType:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number {low}..{high}, got {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be {low}..{high}, got {value}")
        return value

    return parse


def _positive(text: str, unit: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of {unit}, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive, finite number of {unit}, got {text}")
    return value


def positive_seconds(text: str) -> float:
    """A positive, finite number of sim seconds."""
    return _positive(text, "sim seconds")


def positive_wall_seconds(text: str) -> float:
    """A positive, finite number of wall seconds."""
    return _positive(text, "wall seconds")


def speed(text: str) -> str:
    if text == "max":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be 'max' or a positive real-time factor such as 1 or 4.5, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be 'max' or a positive, finite real-time factor, got {text}")
    return f"{value:g}"


def finite_speed(text: str) -> str:
    value = speed(text)
    if value == "max":
        raise argparse.ArgumentTypeError("must be a finite real-time factor such as 1 (the comparison is against max)")
    return value


def non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


robots = count(1, MAX_ROBOTS)  # a fleet size, as `auro up --robots` and `auro chaos --robots` take it
