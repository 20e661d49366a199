"""Which published layout a TFRecord file is, by its content, and a motion shard's units.

Three layouts share TFRecord framing: perception v1 segment files (``Frame`` records, one
segment per file), Waymo Motion dataset shards (``Scenario`` records, one scenario per record,
many per file: ``training.tfrecord-00000-of-01000``) and the motion dataset's other layout,
``tf.Example`` records of fixed-size tensors (``state/past/x`` ...), which drivecast does not
read. A file's layout is that of its first readable record, never its name; ``--format``
forces one (``FORMATS``: auto, the default, v1, womd, v2).

Perception v2 is not a TFRecord layout but folders of Parquet components, recognised by their
content when the inputs are listed (``sources.scan_inputs``: a component folder holding a
Parquet file with a ``key.segment_context_name`` column), one ``v2.ComponentSource`` per
segment. ``--format v2`` cannot make other files v2: it reads only those segments, and every
TFRecord file or tar among the inputs is a listing problem naming the format; ``--format v1``
or ``womd`` likewise leaves v2 segments unread (a listing problem each). With ``auto`` all
three layouts are read side by side.

``expand_layouts`` is the one dispatch point between listing and plan: it turns every plain
file that is a motion shard into one source per record (``SegmentSource.scenario_record``; one
scenario is one segment, one unit of work), and a tf.Example file into a listing problem (a
dead letter naming the layout). Tar members are perception segment files, as are files the
ledger already knows (they are not read again to be recognised).
"""

from __future__ import annotations

import struct
from collections.abc import Collection

from pipelines.waymo.scenarios import (
    TF_EXAMPLE_LAYOUT,
    is_frame,
    is_scenario,
    is_tf_example,
)
from pipelines.waymo.sources import InputListing, InputProblem, SegmentSource, open_file
from pipelines.waymo.tfrecord import (
    FOOTER_BYTES,
    HEADER_BYTES,
    RecordError,
    iter_indexed_records,
    masked_crc,
)
from pipelines.waymo.v2 import ComponentSource

AUTO, V1, WOMD, V2 = "auto", "v1", "womd", "v2"
FORMATS = (AUTO, V1, WOMD, V2)  # the etl CLI's --format choices (ETLConfig.format)
TF_EXAMPLE = "tf_example"
UNKNOWN = "unknown"
# Records tried before a file whose records are all unreadable is left to the v1 reader.
_PROBE_RECORDS = 4


def record_layout(data: bytes | memoryview) -> str:
    """The layout of one record: V1 (a Frame), WOMD (a Scenario), TF_EXAMPLE or UNKNOWN."""
    if is_frame(data):
        return V1
    if is_scenario(data):
        return WOMD
    return TF_EXAMPLE if is_tf_example(data) else UNKNOWN


def file_layout(source: SegmentSource) -> str:
    """The layout of a file's first readable record (UNKNOWN when none of the first few is
    one: the v1 reader then dead-letters each record, as for any file it cannot read)."""
    try:
        with source.open() as stream:
            for i, _, data in iter_indexed_records(
                stream, source.display, size=source.size, on_bad_data=lambda _e: None
            ):
                layout = record_layout(data)
                if layout != UNKNOWN or i + 1 >= _PROBE_RECORDS:
                    return layout
    except (RecordError, OSError):
        pass
    return UNKNOWN


def list_shard(source: SegmentSource) -> list[SegmentSource]:
    """One source per record of a motion shard, found by reading each 12-byte record header
    and seeking over the data (no scenario is parsed). A header that cannot be trusted (its
    CRC is wrong) or a record cut by the end of the file makes one last source of the rest,
    whose reading the segment stage dead-letters, naming the record's index."""
    out: list[SegmentSource] = []
    offset, index = 0, 0
    with open_file(source.path) as stream:
        while offset < source.size:
            stream.seek(offset)
            header = stream.read(HEADER_BYTES)
            rest = source.size - offset
            intact = (
                len(header) == HEADER_BYTES
                and masked_crc(header[:8]) == struct.unpack("<I", header[8:])[0]
            )
            size = HEADER_BYTES + struct.unpack("<Q", header[:8])[0] + FOOTER_BYTES if intact else 0
            if not intact or size > rest:
                out.append(source._replace(offset=offset, size=rest, scenario_record=index))
                break
            out.append(source._replace(offset=offset, size=size, scenario_record=index))
            offset += size
            index += 1
    return out


def expand_layouts(listing: InputListing, fmt: str = AUTO, known: Collection[str] = ()) -> None:
    """Recognise each plain file of ``listing`` and expand motion shards, in place (see the
    module docstring). ``known``: fingerprints the ledger holds (never read to be recognised).
    Idempotent: record sources are left as they are."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, not {fmt!r}")
    sources: list[SegmentSource] = []
    for source in listing.sources:
        if isinstance(source, ComponentSource) or fmt == V2:
            if isinstance(source, ComponentSource) == (fmt in (AUTO, V2)):
                sources.append(source)
            elif fmt == V2:
                reason = (
                    "not read: --format v2 reads only perception v2 component folders "
                    "(DIR/<component>/<context>.parquet), not TFRecord files or tars"
                )
                listing.problems.append(InputProblem(source.display, reason))
            else:
                reason = (
                    f"not read: perception v2 Parquet components, but --format {fmt} "
                    "(auto or v2 reads them)"
                )
                listing.problems.append(InputProblem(source.display, reason))
            continue
        if source.member is not None or source.scenario_record is not None or fmt == V1:
            sources.append(source)
            continue
        if fmt == AUTO and source.fingerprint in known:
            sources.append(source)
            continue
        layout = WOMD if fmt == WOMD else file_layout(source)
        if layout == WOMD:
            try:
                sources.extend(list_shard(source))
            except OSError as e:
                listing.problems.append(
                    InputProblem(source.path, f"cannot read the file: {e}", True)
                )
        elif layout == TF_EXAMPLE:
            reason = f"not read: a file of tf.Example records, {TF_EXAMPLE_LAYOUT}"
            listing.problems.append(InputProblem(source.path, reason))
        else:
            sources.append(source)
    listing.sources[:] = sources
