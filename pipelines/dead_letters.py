"""Dead letters: one row per rejected record (or whole file), naming the file, index and reason.

Every stage of the ETL routes what it rejects here; nothing is dropped silently. The rows are
those of ``feature_store.schema.DEAD_LETTERS``, written one file per segment (or per embedding
unit, or per unreadable input file) by ``write_letters``.
"""

from __future__ import annotations

import contextlib

from feature_store import fsio, schema
from feature_store import store as fstore

WHOLE_FILE = -1  # record_index of a letter about a whole file (or member), not one record


def dead_letter(source: str, index: int, stage: str, reason: str, segment: str | None) -> dict:
    """One row of the dead_letters table (``index``: record index, or WHOLE_FILE)."""
    return {
        "source": source,
        "record_index": index,
        "segment": segment,
        "stage": stage,
        "reason": reason,
    }


def columns(table: schema.Table, rows: list[dict]) -> dict[str, list]:
    """Row dicts as the column lists of ``table`` (what store.write_table takes)."""
    return {c.name: [r[c.name] for r in rows] for c in table.columns}


def embed_letters_name(segment: str, model_id: str, camera: str) -> str:
    """The dead-letter file name of one embedding unit under one model id: its images that
    cannot be embedded (stage ``embed``), rewritten by every attempt of the unit."""
    return f"{segment}.embed.{model_id}.{camera}"


def images_letters_name(segment: str, camera: str) -> str:
    """The dead-letter file name of the previews an embedding unit makes of one embedded
    camera: its images that cannot be decoded (stage ``images``)."""
    return f"{segment}.images.{camera}"


def letters_file(store: str, name: str) -> str:
    """The dead-letter file of ``name`` (a segment, an embedding unit or an input file)."""
    return fstore.segment_file(store, schema.DEAD_LETTERS, name)


def stage_letters(store: str, name: str, letters: list[dict]) -> fstore.Staged | None:
    """Stage the dead letters of ``name`` (see ``write_letters``); None when nothing to write."""
    if not letters and not fsio.exists(letters_file(store, name)):
        return None
    rows = columns(schema.DEAD_LETTERS, letters)
    return fstore.stage_table(store, schema.DEAD_LETTERS, name, rows)


def write_letters(store: str, name: str, letters: list[dict]) -> None:
    """Write the dead letters of ``name`` (a segment, or a segment's embedding unit); with none,
    only an earlier run's file is overwritten (emptied), so a clean segment writes no file."""
    staged = stage_letters(store, name, letters)
    if staged is not None:
        try:
            fstore.commit([staged])
        except BaseException:
            fstore.discard([staged])
            raise


def read_letters(store: str, name: str) -> list[dict]:
    """The dead letters of ``name`` now in the store ([] when it has no file)."""
    path = letters_file(store, name)
    if not fsio.exists(path):
        return []
    return fsio.read_table(path).to_pylist()


def clear_letters(store: str, name: str) -> None:
    """Remove the dead-letter file of ``name``, if any (its problem is gone)."""
    with contextlib.suppress(FileNotFoundError):
        fsio.remove(letters_file(store, name))
