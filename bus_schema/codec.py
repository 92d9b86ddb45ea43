"""JSON codec for bus payloads, with typed decode errors and a size limit."""

from __future__ import annotations

from typing import TypeVar

import zenoh
from pydantic import BaseModel, ValidationError

ENCODING = zenoh.Encoding.APPLICATION_JSON
MAX_PAYLOAD = 4 * 1024 * 1024  # [bytes]; a camera frame is well under this

M = TypeVar("M", bound=BaseModel)


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected type."""

    def __init__(self, message_type: str, reason: str) -> None:
        super().__init__(f"not a valid {message_type}: {reason}")
        self.message_type = message_type
        self.reason = reason


def encode(message: BaseModel) -> bytes:
    return message.model_dump_json().encode("utf-8")


def decode(message_type: type[M], payload: bytes) -> M:
    """Validate `payload` as JSON of `message_type`; raises DecodeError, never anything else."""
    name = message_type.__name__
    if len(payload) > MAX_PAYLOAD:
        raise DecodeError(name, f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    if not payload:
        raise DecodeError(name, "empty payload")
    try:
        return message_type.model_validate_json(payload)
    except ValidationError as exc:
        errors = exc.errors(include_url=False, include_input=False)
        summary = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or '<root>'}: {e['msg']}" for e in errors[:3])
        more = f" (+{len(errors) - 3} more)" if len(errors) > 3 else ""
        raise DecodeError(name, summary + more) from None
    except (ValueError, RecursionError) as exc:  # e.g. invalid UTF-8, absurd nesting
        raise DecodeError(name, str(exc)[:200]) from None
