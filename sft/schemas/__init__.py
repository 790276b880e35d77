"""JSON Schemas (draft 2020-12) of the files that sft writes for other programs to read.

- ``result``: ``result.json`` of ``sft fit`` (:func:`sft.pipeline.folder.write_results`);
- ``bench-results``: ``results.json`` of ``sft bench`` (:func:`sft.eval.bench.run_bench`).

Each document carries ``schema_version``; it changes when a field changes meaning or goes away
(new optional fields keep it). ``docs/formats.md`` describes the fields.

    >>> from sft.schemas import schema_path, validate
    >>> schema_path("result").name
    'result.schema.json'
    >>> validate({"schema_version": 1}, "result")
    Traceback (most recent call last):
    ...
    sft.errors.InputError: result.json: at $: 'method' is a required property
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

from sft.errors import InputError

__all__ = ["SCHEMAS", "schema_path", "load_schema", "validate"]

SCHEMAS = {"result": "result.json", "bench-results": "results.json"}  # name -> the file it describes


def schema_path(name: str) -> Path:
    """The schema file of ``name`` (one of :data:`SCHEMAS`).

    Raises:
        InputError: an unknown name (the known ones listed).
    """
    if name not in SCHEMAS:
        raise InputError(f"unknown schema {name!r}; available: {', '.join(SCHEMAS)}")
    return Path(__file__).resolve().parent / f"{name}.schema.json"


@functools.cache
def load_schema(name: str) -> dict:
    """The schema ``name`` as a dict (read once)."""
    return json.loads(schema_path(name).read_text())


def validate(document: dict, name: str) -> None:
    """Check ``document`` (a parsed JSON file) against the schema ``name``.

    Raises:
        InputError: the first error, as jsonschema ranks them (``best_match``), with the path to
            the offending value (``$.quality.reasons``) and jsonschema's message.
    """
    import jsonschema

    schema = load_schema(name)
    validator = jsonschema.Draft202012Validator(schema)
    error = jsonschema.exceptions.best_match(validator.iter_errors(document))
    if error is not None:
        raise InputError(f"{SCHEMAS[name]}: at {error.json_path}: {error.message}")
