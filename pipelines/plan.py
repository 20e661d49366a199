"""What an ETL run must do, decided from the inputs, the ledger and the store before Beam or
torch is imported: when nothing is to do, a run pays for neither.

A segment's identity is its context name (the frames'), never its file name. Each source is
matched to the ledger by its fingerprint (file or member name, offset, size, mtime: a moved
tar matches, a changed file does not); a source the ledger does not know is *peeked*: its first
readable frame names its segment (one record read). Sources are then grouped by segment:

- one source: processed unless the ledger already holds it, with this config, with every file
  the ledger lists still present (ledger.is_done);
- several sources of one segment (a copy under another name, a file holding another segment's
  frames): the source with the most frames of the segment is read (ties: the first by name), the
  others are not. They are named in the summary, a conflicting one (other bytes) also in the dead
  letters, and their fingerprints are kept in the segment's ledger row, so a plain rerun reads
  none of them again. Deciding needs the frames counted in each source, which is done only when
  a group holds a source the ledger does not know.

With ``--followers all`` each motion scenario also gives one source per follower (a vehicle
track that can give a window, scenarios.follower_tracks): the record's bytes with that track as
the ego (``SegmentSource.ego_track``, in its fingerprint), its segment ``<scenario id>/<track
id>``, planned as any segment. Which tracks are followers is in the record's bytes only, so
such a run reads every scenario record once (the peek of a record it does not know, or one
read of a record the ledger holds), also when every segment is done: a rerun reads, but
processes and writes nothing.

Units (``Plan.units``, what the pipeline fans out): a perception segment is one; a motion
shard is one (work_items.ShardWork), written as one file per table. Done-ness stays per
segment, but a shard holding any segment to do is processed whole, every segment of it the run
finds (done, failed or not), since its files are rewritten; ``work`` still names only the
segments to do, and only those are the run's processed segments.
"""

from __future__ import annotations

import hashlib
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

from feature_store import fsio
from feature_store import store as fstore
from feature_store.schema import CAMERAS
from pipelines.config import ETLConfig
from pipelines.dead_letters import WHOLE_FILE, dead_letter, embed_letters_name, read_letters
from pipelines.ledger import FAILED, is_done
from pipelines.waymo import v2
from pipelines.waymo.layouts import expand_layouts
from pipelines.waymo.reader import image_sizes, read_frames
from pipelines.waymo.scenarios import follower_tracks, read_scenario, scenario_segment
from pipelines.waymo.sources import InputListing, SegmentSource, scan_inputs
from pipelines.work_items import EmbedUnit, SegmentWork, ShardWork, fallback_name, shard_unit

CAMERA_CHOICES = {
    "none": (),
    "FRONT": ("FRONT",),
    "all": CAMERAS,
}
_IDENTITY_FIELDS = ("context", "timestamp_micros")
_PEEK_THREADS = 8  # peeks are I/O (one record each, maybe in object storage)


@dataclass
class Plan:
    """What a run must do, decided from the ledger and the store before any pipeline starts.

    ``work``: segments to process. ``to_embed``: embedding units of segments processed before.
    ``regions_to_embed``: ``(segment, region camera)`` units of those segments whose region
    crops lack vectors (``--regions`` and an embedding model; pipelines/region_embed.py).
    ``done``: segment -> its source, for segments the ledger holds as ok or partial.
    ``same_sources``: lines naming sources not read because they are the same bytes as the one
    read (a file listed twice, an exact copy); ``conflicts``: sources of a segment with other
    bytes, not read (also dead letters); ``decided_before``: sources an earlier run resolved
    so (kept in the ledger, not read again). ``skipped``: sources already done.
    """

    listing: InputListing
    work: list[SegmentWork]
    to_embed: list[EmbedUnit]
    done: dict[str, SegmentSource]
    skipped: int
    failed_before: list[str] = field(default_factory=list)
    same_sources: list[str] = field(default_factory=list)
    conflicts: list[str] = field(default_factory=list)
    decided_before: list[str] = field(default_factory=list)
    model_id: str | None = None
    region_model_id: str | None = None  # the crops' (region_model_id_of)
    # Source fingerprint -> the cameras of the first frame, for sources the plan peeked.
    cameras_of: dict[str, frozenset[str]] = field(default_factory=dict)
    # What the pipeline processes: each segment of ``work`` alone, or in its shard's unit.
    units: list[SegmentWork | ShardWork] = field(default_factory=list)
    regions_to_embed: list[tuple[str, str]] = field(default_factory=list)

    @property
    def sources(self) -> list[SegmentSource]:
        return self.listing.sources

    @property
    def to_process(self) -> list[SegmentSource]:
        return [w.source for w in self.work]

    @property
    def nothing_to_do(self) -> bool:
        return not self.work and not self.to_embed and not self.regions_to_embed

    def embedding_units(self, cameras: tuple[str, ...]) -> int:
        """How many (segment, camera) units a run embedding ``cameras`` will embed: each
        segment to process for the cameras its first frame has (all of ``cameras`` for a
        source the plan did not peek), and the units of segments processed before."""
        want = frozenset(cameras)
        return len(self.to_embed) + sum(
            len(want & self.cameras_of.get(w.source.fingerprint, want)) for w in self.work
        )


def _ignore(_error) -> None:
    """Peeks and counts skip bad records silently: the segment stage dead-letters each."""


def peek_segment(source: SegmentSource) -> tuple[str | None, frozenset[str]]:
    """The context name of the first readable frame of ``source`` (None: none is readable),
    and the cameras of its images (read off the wire: no JPEG is copied). A motion scenario's
    segment is its ``scenario_id``; it has no cameras. A v2 segment's: v2.peek."""
    if isinstance(source, v2.ComponentSource):
        return v2.peek(source)
    if source.scenario_record is not None:
        return scenario_name(source), frozenset()
    try:
        for _, frame, record in read_frames(
            source, "skip", _ignore, fields=_IDENTITY_FIELDS, with_data=True
        ):
            return frame.context.name, frozenset(name for name, _ in image_sizes(record))
    except Exception:  # noqa: BLE001 (unreadable now: the stage reports it, naming the cause)
        return None, frozenset()
    return None, frozenset()


def count_frames(source: SegmentSource, segment: str) -> int:
    """How many distinct frames (timestamps) of ``segment`` ``source`` holds (a scenario:
    its steps)."""
    if isinstance(source, v2.ComponentSource):
        return v2.count_frames(source, segment)
    if source.scenario_record is not None:
        try:
            read = read_scenario(source, _ignore)
        except Exception:  # noqa: BLE001 (unreadable now: nothing of it counts)
            return 0
        ok = read is not None and _segment_of(read[1], source) == segment
        return len(read[1].timestamps_seconds) if ok else 0
    seen: set[int] = set()
    try:
        for _, frame in read_frames(source, "skip", _ignore, fields=_IDENTITY_FIELDS):
            if frame.context.name == segment:
                seen.add(frame.timestamp_micros)
    except Exception:  # noqa: BLE001 (what was read so far counts)
        pass
    return len(seen)


def _segment_of(scenario, source: SegmentSource) -> str | None:
    """The segment of a one-record motion source: its scenario's, or its follower's (None: the
    source's ego track is not one of the scenario's tracks)."""
    try:
        return scenario_segment(scenario, source.ego_track)
    except IndexError:
        return None


def scenario_name(source: SegmentSource) -> str | None:
    """The segment of a one-record motion source (None: the record is not a Scenario)."""
    try:
        read = read_scenario(source, _ignore)
    except Exception:  # noqa: BLE001 (unreadable now: the stage reports it, naming the cause)
        return None
    return None if read is None else _segment_of(read[1], source)


def follower_sources(source: SegmentSource) -> tuple[str | None, list[tuple[SegmentSource, str]]]:
    """The scenario id of a motion record (None: not a readable Scenario) and, for each of its
    followers (scenarios.follower_tracks), the source with that track as the ego and its
    segment."""
    try:
        read = read_scenario(source, _ignore)
    except Exception:  # noqa: BLE001 (unreadable now: the stage reports it, naming the cause)
        return None, []
    if read is None:
        return None, []
    scenario = read[1]
    followers = [source._replace(ego_track=k) for k in follower_tracks(scenario)]
    return scenario.scenario_id, [(f, _segment_of(scenario, f)) for f in followers]


def add_followers(listing: InputListing, name_of: dict[str, str | None]) -> None:
    """``--followers all``: the follower sources of every motion record of ``listing`` join it
    (once: a listing planned again keeps them), named in ``name_of`` with their records, so
    that neither is peeked again (see the module docstring)."""
    records = [s for s in listing.sources if s.scenario_record is not None and s.ego_track is None]
    present = {s.fingerprint for s in listing.sources}
    for record, (sid, followers) in zip(records, _map(follower_sources, records), strict=True):
        if sid is not None:
            name_of.setdefault(record.fingerprint, sid)
        for follower, segment in followers:
            name_of.setdefault(follower.fingerprint, segment)
            if follower.fingerprint not in present:
                present.add(follower.fingerprint)
                listing.sources.append(follower)


def content_sha256(source: SegmentSource) -> str:
    """sha256 of a source's bytes (only for two sources of one segment of the same size)."""
    if isinstance(source, v2.ComponentSource):
        return v2.content_sha256(source)
    h = hashlib.sha256()
    with source.open() as stream:
        for chunk in iter(lambda: stream.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _map(fn, items: list) -> list:
    if len(items) < 2:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(_PEEK_THREADS) as pool:
        return list(pool.map(fn, items))


@dataclass
class _Group:
    """The sources of one segment and how they were resolved."""

    segment: str
    winner: SegmentSource
    others: list[str] = field(default_factory=list)  # fingerprints not read
    same: list[str] = field(default_factory=list)  # summary lines: the same bytes
    conflicts: list[str] = field(default_factory=list)  # summary lines: other bytes
    decided_before: list[str] = field(default_factory=list)  # summary lines: an earlier run's
    letters: list[dict] = field(default_factory=list)


def _resolve(segment: str, sources: list[SegmentSource], row: dict | None) -> _Group:
    """Which source of ``segment`` is read (see the module docstring)."""
    fps = {s.fingerprint for s in sources}
    if row is not None and row.get("source_fingerprint") in fps:
        known = {row["source_fingerprint"], *(row.get("other_sources") or [])}
        if fps <= known:  # decided before: read none again
            winner = next(s for s in sources if s.fingerprint == row["source_fingerprint"])
            return _describe(segment, winner, sources, {})
    if len(fps) == 1:
        return _describe(segment, sources[0], sources, {})
    distinct = list({s.fingerprint: s for s in sources}.values())
    counts = dict(zip((s.fingerprint for s in distinct), _map(
        lambda s: count_frames(s, segment), distinct), strict=True))  # fmt: skip
    winner = min(sources, key=lambda s: (-counts[s.fingerprint], s.display))
    return _describe(segment, winner, sources, counts)


def _describe(
    segment: str, winner: SegmentSource, sources: list[SegmentSource], counts: dict[str, int]
) -> _Group:
    group = _Group(segment, winner)
    for s in sources:
        if s is winner:
            continue
        if s.fingerprint == winner.fingerprint:
            group.same.append(f"{s.display}: the same file as {winner.display}")
            continue
        group.others.append(s.fingerprint)
        if not counts:  # decided by an earlier run, which wrote the letters
            group.decided_before.append(
                f"{s.display}: segment {segment} is read from {winner.display}"
            )
        elif s.size == winner.size and content_sha256(s) == content_sha256(winner):
            group.same.append(f"{s.display}: an exact copy of {winner.display}")
        else:
            reason = (
                f"holds {counts[s.fingerprint]} frames of segment {segment!r}, which is read "
                f"from {winner.display} ({counts[winner.fingerprint]} frames): not read"
            )
            group.conflicts.append(f"{s.display}: {reason}")
            group.letters.append(dead_letter(s.display, WHOLE_FILE, "conflict", reason, segment))
    group.others = sorted(set(group.others))
    return group


def missing_embedding_units(
    cfg: ETLConfig, model_id: str, done: dict[str, SegmentSource]
) -> list[EmbedUnit]:
    """(segment, camera) units of processed segments whose images lack vectors under the id.

    An image the unit's last attempt could not embed (a dead letter of stage ``embed`` in the
    unit's letters file: bytes that do not decode) is not missing: it would fail again. An
    attempt that failed for the environment wrote no letters, so its images still are.
    """
    cameras = CAMERA_CHOICES[cfg.cameras]
    if not cameras or not done:
        return []
    from feature_store.embeddings import missing_images  # DuckDB: light, no Beam, no torch

    t = missing_images(cfg.store, model_id, None, cameras)
    missing = Counter(
        zip(t.column("segment").to_pylist(), t.column("camera").to_pylist(), strict=True)
    )
    return [
        EmbedUnit(done[seg], seg, cam)
        for (seg, cam), n in sorted(missing.items())
        if seg in done and n > _unembeddable(cfg.store, seg, model_id, cam)
    ]


def missing_region_units(
    cfg: ETLConfig, model_id: str, done: dict[str, SegmentSource]
) -> list[tuple[str, str]]:
    """``(segment, region camera)`` units of processed segments whose region crops lack
    vectors under the id (none without ``--regions``); a crop dead-lettered as not embeddable
    is not missing, as for ``missing_embedding_units``."""
    if not cfg.regions or not done:
        return []
    from feature_store.embeddings import missing_region_units as missing

    return [
        (seg, cam)
        for seg, cam, n in missing(cfg.store, model_id, sorted(done), list(cfg.regions))
        if n > _unembeddable(cfg.store, seg, model_id, cam)
    ]


def _unembeddable(store: str, segment: str, model_id: str, camera: str) -> int:
    """Images of a unit its last attempt dead-lettered as not embeddable (one letter each)."""
    letters = read_letters(store, embed_letters_name(segment, model_id, camera))
    return sum(d["stage"] == "embed" for d in letters)


def model_id_of(cfg: ETLConfig) -> str | None:
    """The embedding model id of ``cfg`` (None with ``--cameras none``); no torch import."""
    if not CAMERA_CHOICES[cfg.cameras]:
        return None
    from pipelines.embedding.ids import model_id_of as of

    return of(cfg.embedding_model, cfg.weights, cfg.seed)


def region_model_id_of(cfg: ETLConfig) -> str | None:
    """The model id of ``cfg``'s region crops' vectors (None when it embeds nothing or cuts
    no region): the run's model fed each crop at its own size (embedding/ids.py)."""
    if not CAMERA_CHOICES[cfg.cameras] or not cfg.regions:
        return None
    from pipelines.embedding.ids import region_model_id_of as of

    return of(cfg.embedding_model, cfg.weights, cfg.seed)


def plan(cfg: ETLConfig, listing: InputListing | None = None) -> Plan:
    """Decide what to do with ``cfg.input`` (``listing``: already scanned) against the store."""
    listing = scan_inputs(cfg.input) if listing is None else listing
    ledger = fstore.read_ledger(cfg.store) if fsio.isdir(cfg.store) else {}
    name_of: dict[str, str | None] = {}  # fingerprint -> segment, from the ledger or a peek
    for segment, row in ledger.items():
        for fp in [row.get("source_fingerprint"), *(row.get("other_sources") or [])]:
            if fp:
                name_of.setdefault(fp, segment)
    # Motion shards become a source per scenario. A file the ledger holds as read (not failed:
    # an earlier --format v1 run of a shard) is a perception file, not read to be recognised.
    read_before = {fp for fp, seg in name_of.items() if ledger[seg]["status"] != FAILED}
    expand_layouts(listing, cfg.format, read_before)
    if cfg.followers == "all":
        add_followers(listing, name_of)
    unknown = list({s.fingerprint: s for s in listing.sources if s.fingerprint not in name_of})
    by_fp = {s.fingerprint: s for s in listing.sources}
    peeks = dict(zip(unknown, _map(peek_segment, [by_fp[fp] for fp in unknown]), strict=True))
    name_of.update({fp: name for fp, (name, _) in peeks.items()})
    groups: dict[str, list[SegmentSource]] = {}
    named: set[str] = set()  # segments that a frame (not only a file name) named
    for src in listing.sources:
        name = name_of[src.fingerprint]
        groups.setdefault(name or fallback_name(src), []).append(src)
        if name:
            named.add(name)
    out = Plan(
        listing, [], [], {}, 0, model_id=model_id_of(cfg), region_model_id=region_model_id_of(cfg)
    )
    out.cameras_of = {fp: cameras for fp, (name, cameras) in peeks.items() if name}
    shards: dict[str, list[SegmentWork]] = {}  # unit -> every segment of it, to do or not
    for segment in sorted(groups):
        row = ledger.get(segment)
        group = _resolve(segment, groups[segment], row)
        out.same_sources.extend(group.same)
        out.conflicts.extend(group.conflicts)
        out.decided_before.extend(group.decided_before)
        before = None if row is None else tuple(row.get("files") or ())
        name = segment if segment in named else None
        letters = tuple(group.letters)
        seg_work = SegmentWork(group.winner, name, tuple(group.others), letters, before)
        unit = shard_unit(group.winner)
        if unit is not None:
            shards.setdefault(unit, []).append(seg_work)
        if cfg.force or not is_done(cfg, row, group.winner, group.others):
            out.work.append(seg_work)
            if unit is None:
                out.units.append(seg_work)
        elif row["status"] == FAILED:
            out.failed_before.append(f"{group.winner.display}: {row['error']}")
            out.skipped += 1
        else:
            out.done[segment] = group.winner
            out.skipped += 1
    pending = {shard_unit(w.source) for w in out.work}
    out.units.extend(ShardWork(u, tuple(ws)) for u, ws in sorted(shards.items()) if u in pending)
    if out.model_id is not None:
        out.to_embed = missing_embedding_units(cfg, out.model_id, out.done)
    if out.region_model_id is not None:
        out.regions_to_embed = missing_region_units(cfg, out.region_model_id, out.done)
    return out
