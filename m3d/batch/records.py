"""A job's record, OUTDIR/JOB-ID/job.json: read back and checked key by key, because a person
may have edited it (or copied it from elsewhere) and both the batch and its report trust it.

A record names its files with paths relative to the batch folder (`JOB-ID/NAME.glb`), so that a
folder moved, copied or made on a Ray worker stays whole. `read_record` returns a record whose
every key the batch and the report read has the type they expect, or raises `BadRecord` saying
which key is wrong; keys it does not know are kept as they are.
"""

import json
import math
from pathlib import Path, PurePosixPath

from m3d.formats import json_text

STATUSES = ("done", "failed")
RECORD_BYTES = 1_000_000  # m3d writes a few kilobytes; a hand-edited file of more is refused


class BadRecord(ValueError):
    """A job.json that is not a record m3d can use; the message says what is wrong in it."""


def in_batch(job_id: str, name: str) -> str:
    """The path of the file `name` of the job `job_id`, relative to the batch folder."""
    return f"{job_id}/{name}"


def job_file(folder: Path, relative: str) -> Path:
    """The file a record names as `relative` (JOB-ID/NAME), found in the job folder `folder`
    (wherever that folder is: a Ray worker's temporary copy of it, say)."""
    return folder / PurePosixPath(relative).name


def finished(folder: Path) -> dict | None:
    """The record of a job done before in `folder`, or None (none, not done, or not usable)."""
    try:
        record = read_record(folder / "job.json")
    except (OSError, BadRecord):
        return None
    return record if record["status"] == "done" else None


def read_record(path: Path) -> dict:
    """The record in `path`, checked; OSError when it cannot be read, BadRecord when it is not
    a record."""
    with open(path, "rb") as stream:
        data = stream.read(RECORD_BYTES + 1)
    if len(data) > RECORD_BYTES:
        raise BadRecord(f"more than {RECORD_BYTES} bytes; m3d writes a few thousand")
    try:
        record = json_text.loads(data)
    except json.JSONDecodeError as error:
        raise BadRecord(f"not JSON ({error.msg})") from None
    except UnicodeDecodeError:
        raise BadRecord("not UTF-8 text") from None
    if not isinstance(record, dict):
        raise BadRecord("not a JSON object")
    check_record(record)
    return record


def check_record(record: dict) -> None:
    """Raise BadRecord naming the first key of `record` that is missing or of the wrong type."""
    _expect(record, "id", _is_name, "the name of a job folder", required=True)
    for key in ("name", "prompt"):
        _expect(record, key, _is_text, "a string", required=True)
    if record.get("status") not in STATUSES:
        raise BadRecord(f"status: {record.get('status')!r}; a record says done or failed")
    _expect(record, "seed", _is_integer, "an integer")
    for key in ("error", "sweep", "source"):
        _expect(record, key, _is_text, "a string or null")
    _expect(record, "values", _is_values, "a table of strings and numbers")
    _expect(record, "variables", _is_variables, "a table of lists of strings and numbers")
    _expect(record, "scores", _is_scores, "a table of numbers (and the files scored)")
    _expect(record, "seconds", _is_seconds, "a table of numbers of seconds")
    for key in ("total_s", "wall_s"):
        _expect(record, key, _is_number, "a number of seconds")
    _expect(record, "files", _is_paths, "a list of paths in the batch folder (JOB-ID/NAME)")
    for key in ("turntable", "viewed"):
        _expect(record, key, _is_path, "a path in the batch folder (JOB-ID/NAME)")
    _expect(record, "ran_on", lambda v: isinstance(v, dict), "a table")


def _expect(record: dict, key: str, test, wanted: str, required: bool = False) -> None:
    if key not in record or (record[key] is None and not required):
        if required:
            raise BadRecord(f"no {key!r}; a record has one")
        return
    if not test(record[key]):
        raise BadRecord(f"{key}: {_shown(record[key])} is not {wanted}")


def _shown(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:60] + "…"


def _is_text(value) -> bool:
    return isinstance(value, str)


def _is_integer(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    number = isinstance(value, int | float) and not isinstance(value, bool)
    return number and math.isfinite(value)


def _is_value(value) -> bool:
    return isinstance(value, str) or _is_number(value)


def _is_values(value) -> bool:
    return isinstance(value, dict) and all(_is_value(v) for v in value.values())


def _is_variables(value) -> bool:
    lists = isinstance(value, dict) and all(isinstance(v, list) for v in value.values())
    return lists and all(_is_value(item) for v in value.values() for item in v)


def _is_scores(value) -> bool:
    """Numbers (null where a score could not be computed), the files scored and the prompt."""
    if not isinstance(value, dict):
        return False
    kinds = {"input": _is_path, "against": _is_path, "prompt": _is_text_or_none}
    return all(kinds.get(k, _is_number_or_none)(v) for k, v in value.items())


def _is_text_or_none(value) -> bool:
    return value is None or _is_text(value)


def _is_number_or_none(value) -> bool:
    return value is None or _is_number(value)


def _is_name(value) -> bool:
    """A file name in the batch folder: no folders, no URL."""
    return _is_path(value) and "/" not in value and value not in (".", "..")


def _is_seconds(value) -> bool:
    return isinstance(value, dict) and all(_is_number(v) for v in value.values())


def _is_path(value) -> bool:
    """A relative path that stays in the batch folder and is no URL (the report links it)."""
    if not isinstance(value, str) or not value or ":" in value or "\\" in value:
        return False
    path = PurePosixPath(value)
    return not path.is_absolute() and ".." not in path.parts


def _is_paths(value) -> bool:
    return isinstance(value, list) and all(_is_path(v) for v in value)
