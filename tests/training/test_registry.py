"""The registry: versions appear whole or not at all, references resolve, the champion alias.

Every test that takes ``root`` runs three times, from the same code: on a local folder, on a
bucket of a real local S3 server (``moto_server``) and on one of a local GCS emulator
(``gcp-storage-emulator``), each its own process (tests/helpers/object_storage.py). The
emulator does not enforce GCS's ``ifGenerationMatch``: what needs the refusal is shown on S3
and locally, and on gs:// the precondition sent is read from the emulator's request log.
"""

import multiprocessing as mp
import os
import threading
import time

import pytest
from object_storage import BACKENDS, bucket_server, forget_clients, needs_the_refusal

from feature_store import fsio
from training.registry import (
    CHAMPION,
    AliasMoved,
    BadReference,
    ModelRef,
    NotRegistered,
    Registry,
    parse_ref,
    trained_ref,
)


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    yield from bucket_server("s3", str(tmp_path_factory.mktemp("s3") / "server.log"))


@pytest.fixture(scope="module")
def gs(tmp_path_factory):
    yield from bucket_server("gs", str(tmp_path_factory.mktemp("gs") / "server.log"))


# The object-storage runs start a server (~1.5 s of CPU and the clients' imports): make
# test-fast skips them.
@pytest.fixture(params=["local", *(pytest.param(b, marks=pytest.mark.slow) for b in BACKENDS)])
def root(request, tmp_path) -> str:
    """A registry's root: a local folder, or a prefix in a new bucket."""
    if request.param == "local":
        return str(tmp_path / "models")
    return request.getfixturevalue(request.param).bucket() + "/models"


@pytest.fixture(params=BACKENDS)
def server(request):
    """One object-storage server per backend (the tests of what only object storage has)."""
    return request.getfixturevalue(request.param)


def listing(path: str) -> set[str]:
    return set(fsio.listdir(path))


def register(reg: Registry, name: str, dataset: str = "d1", **meta):
    with reg.draft(name) as d:
        with open(d.checkpoint, "wb") as f:
            f.write(b"weights")
        return reg.commit(d, {"dataset_id": dataset, "options": {"quick": True}} | meta)


def test_a_draft_is_invisible_until_committed(root):
    reg = Registry(root)
    with reg.draft("nn") as d:
        open(d.checkpoint, "wb").close()
        assert reg.versions("nn") == [] and reg.names() == []
        e = reg.commit(d, {"dataset_id": "d1"})
    assert [v.version for v in reg.versions("nn")] == ["v0001"] and reg.names() == ["nn"]
    meta = e.meta()
    assert meta["version"] == "v0001" and meta["model"] == "nn" and meta["created_at"]
    assert not os.path.exists(d.path)  # no staging folder left (local, or the upload's)
    assert not [n for n in listing(fsio.join(root, "nn")) if n.startswith(".staging-")]
    assert open(e.checkpoint, "rb").read() == b""  # a local path (remote: a cached copy)


def test_a_failed_registration_leaves_nothing(root):
    reg = Registry(root)
    with pytest.raises(RuntimeError):
        with reg.draft("nn") as d:
            open(d.checkpoint, "wb").close()
            raise RuntimeError("killed while writing")
    assert reg.versions("nn") == []
    assert [p for p in listing(fsio.join(root, "nn")) if not p.startswith(".lock")] == []


def test_a_half_uploaded_version_is_invisible_and_its_number_skipped(server, monkeypatch):
    """A trainer killed mid-upload (here: its second upload fails) leaves a claimed number and
    some files, but no marker: no listing, no reference and no champion sees that version."""
    root = server.bucket() + "/models"
    reg = Registry(root)
    first = register(reg, "nn")
    uploads, real = [], fsio.upload

    def dies_after_one(src: str, dst: str) -> None:
        if uploads:
            raise ConnectionError("killed mid-upload")
        uploads.append(dst)
        real(src, dst)

    monkeypatch.setattr(fsio, "upload", dies_after_one)
    with pytest.raises(ConnectionError):
        with reg.draft("nn") as d:
            for name in ("checkpoint.pt", "predictions.npz"):
                open(os.path.join(d.path, name), "wb").close()
            reg.commit(d, {"dataset_id": "d1"})
    monkeypatch.setattr(fsio, "upload", real)
    assert fsio.exists(uploads[0]) and "/nn/v0002/" in uploads[0]  # half of v0002 is there
    assert reg.versions("nn") == [first] and reg.resolve("nn") == first
    with pytest.raises(NotRegistered, match="no version v0002"):
        reg.resolve("nn:2")
    third = register(reg, "nn")
    assert third.version == "v0003" and [e.version for e in reg.versions("nn")] == [
        "v0001", "v0003"
    ]  # fmt: skip


def test_a_killed_trainers_files_go_once_its_claim_is_stale_and_its_number_stays_taken(
    server, monkeypatch
):
    """What a trainer killed mid-upload leaves (a claim, some files, no marker) is kept while
    the claim is fresh (it may still be uploading), and removed by the next draft once the
    claim is older than the registry's limit; the claim stays, so the number is not reused,
    and a committed version is never touched."""
    from training import registry

    root = server.bucket() + "/models"
    reg = Registry(root)
    first = register(reg, "nn")
    claim = fsio.join(root, "nn", "v0002.claim")
    left = [fsio.join(root, "nn", "v0002", f) for f in ("checkpoint.pt", "meta.json")]
    fsio.write_bytes(claim, b"{}", exclusive=True)
    for f in left:
        fsio.write_bytes(f, b"half")
    assert register(reg, "nn").version == "v0003"  # a fresh claim: its files stay
    assert all(fsio.exists(f) for f in left)
    time.sleep(1.1)  # past the claim's time as the server stamped it (S3's: to the second)
    monkeypatch.setattr(registry, "_STALE_STAGING_S", 1.0)
    fourth = register(reg, "nn")
    assert fourth.version == "v0004" and not any(fsio.exists(f) for f in left)
    assert fsio.exists(claim) and [e.version for e in reg.versions("nn")] == [
        "v0001", "v0003", "v0004"
    ]  # fmt: skip
    assert fsio.read_bytes(fsio.join(first.path, "checkpoint.pt")) == b"weights"


def _commit_many(root: str, n: int) -> None:
    forget_clients()  # the parent's client is not the child's to use
    reg = Registry(root)
    for _ in range(n):
        register(reg, "lstm_12")


def test_concurrent_trainers_get_distinct_versions(root, request):
    needs_the_refusal(root, request, race=True)  # two claims of one number: one must fail
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_commit_many, args=(root, 5)) for _ in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    assert [p.exitcode for p in procs] == [0, 0, 0]
    versions = [e.version for e in Registry(root).versions("lstm_12")]
    assert versions == [f"v{i:04d}" for i in range(1, 16)]
    assert sorted(e.meta()["version"] for e in Registry(root).versions("lstm_12")) == versions


def test_resolve_name_version_and_champion(root):
    reg = Registry(root)
    a, b = register(reg, "nn"), register(reg, "nn", "d2")
    assert reg.resolve("nn") == b
    assert reg.resolve("nn:v0001") == reg.resolve("nn:1") == reg.resolve("nn:v1") == a
    with pytest.raises(NotRegistered, match="no champion"):
        reg.resolve(CHAMPION)
    with pytest.raises(NotRegistered, match="versions: v0001, v0002"):
        reg.resolve("nn:7")
    with pytest.raises(NotRegistered, match="registered: nn"):
        reg.resolve("lstm_12")
    assert reg.promote("nn:1", reason="first") == a
    assert reg.resolve(CHAMPION) == a and reg.alias() == a
    assert reg.promote("nn") == b
    rec = reg.alias_record()
    assert rec["model"] == "nn" and rec["version"] == "v0002"
    assert rec["previous"] == {"model": "nn", "version": "v0001"}
    with pytest.raises(ValueError, match="not the alias"):
        reg.promote(CHAMPION)


def test_promotion_replaces_the_alias_file_atomically(root):
    reg = Registry(root)
    register(reg, "nn")
    reg.promote("nn")
    before = reg.alias_stamp()
    register(reg, "nn")
    reg.promote("nn")
    # A new file renamed over (a new inode), or a new object (a new ETag): never rewritten.
    assert reg.alias_stamp() not in (before, None)
    assert fsio.read_json(reg.alias_path())["version"] == "v0002"
    assert [f for f in listing(fsio.dirname(reg.alias_path())) if ".tmp-" in f] == []


def test_of_two_concurrent_promoters_one_wins_and_the_other_is_told(root, request):
    """Both read the champion (v0001); the other promoter writes first. The first's write then
    fails (AliasMoved, naming the new champion) instead of replacing a promotion it never saw."""
    needs_the_refusal(root, request)
    mine, theirs = Registry(root), Registry(root)
    for _ in range(3):
        register(mine, "nn")
    mine.promote("nn:1")
    real = Registry._read_alias

    def read_then_lose_the_race(self, alias):
        seen = real(self, alias)
        theirs.promote("nn:3", reason="the other promoter")  # between the read and the write
        return seen

    mine._read_alias = read_then_lose_the_race.__get__(mine)
    told = r"champion was promoted by someone else meanwhile \(now nn:v0003\), so nn:v0002 was not"
    with pytest.raises(AliasMoved, match=told):
        mine.promote("nn:2")
    rec = theirs.alias_record()
    assert (rec["version"], rec["previous"]["version"]) == ("v0003", "v0001")
    assert rec["reason"] == "the other promoter"


def test_racing_promoters_never_both_replace_the_same_champion(root, request):
    """Eight threads promote at once, from one starting champion: each winner's record names,
    as its previous, a champion that no other winner also replaced (no lost promotion)."""
    needs_the_refusal(root, request, race=True)
    reg = Registry(root)
    for _ in range(8):
        register(reg, "nn")
    reg.promote("nn:1")
    start, won, lost = threading.Barrier(8, timeout=60), [], []
    real = Registry._replace_alias

    def replace(self, alias, record, token, entry):
        real(self, alias, record, token, entry)
        won.append(record)  # only a write that succeeded

    def promoter(k: int) -> None:
        r = Registry(root)
        r._replace_alias = replace.__get__(r)
        start.wait()
        try:
            r.promote(f"nn:{k + 1}")
        except AliasMoved:
            lost.append(k)

    threads = [threading.Thread(target=promoter, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert won and len(won) + len(lost) == 8
    replaced = [(r["previous"]["model"], r["previous"]["version"]) for r in won]
    assert len(set(replaced)) == len(replaced), replaced  # no champion replaced twice
    assert reg.alias_record()["version"] in {r["version"] for r in won}


def test_on_gs_each_conditional_write_sends_the_generation_it_read(gs):
    """What the emulator can show of the compare-and-swap (it does not refuse): a claim goes
    out with GCS's ifGenerationMatch=0 (must not exist), and so does the first champion; a
    promotion sends the alias's generation as that promoter read it, so real GCS refuses a
    promoter that lost the race with a 412."""
    root = gs.bucket() + "/models"
    reg = Registry(root)
    register(reg, "nn"), register(reg, "nn")
    reg.promote("nn:1")
    seen = reg.alias_stamp()
    reg.promote("nn:2")
    assert reg.alias_stamp() not in (seen, None)  # each write makes a new generation
    for n in (1, 2):
        assert gs.preconditions(fsio.join(root, "nn", f"v000{n}.claim")) == ["0"]
    assert gs.preconditions(reg.alias_path()) == ["0", seen]


def run_cli(argv):
    from drivecast.cli import main  # the dispatcher prints a verb's UsageError (exit 2)

    return main(argv)


def test_models_list_marks_the_champion_and_has_a_header(root, capsys):
    reg = Registry(root)
    register(reg, "nn")
    e = register(reg, "lstm_12")
    fsio.write_json(fsio.join(e.path, "metrics.json"), {"mae_x": 0.25, "mae_y": 0.125})
    reg.promote("lstm_12")  # the verb's checks: tests/training/test_train_cli.py
    assert run_cli(["models", "list", "--models-dir", root]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:5] == ["MODEL", "VERSION", "CREATED", "DATASET", "QUICK"]
    row = next(line for line in lines if line.startswith("lstm_12"))
    assert row.split()[-3:] == ["0.2500", "0.1250", "champion"] and " d1 " in row
    assert " yes " in row
    assert "champion" not in next(line for line in lines if line.startswith("nn"))


def test_models_list_help_is_its_own(capsys):
    with pytest.raises(SystemExit) as exc:
        run_cli(["models", "list", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: drivecast models list") and "champion" in out


def test_promoting_an_unknown_model_is_one_line(root, capsys):
    assert run_cli(["models", "promote", "nope", "--models-dir", root]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no model 'nope'" in err


def test_one_parser_reads_every_model_reference():
    assert parse_ref("lstm_12") == ModelRef("lstm_12") and str(parse_ref(" lstm_12 ")) == "lstm_12"
    assert parse_ref("lstm_12:3") == parse_ref("lstm_12:v3") == ModelRef("lstm_12", "v0003")
    assert str(parse_ref("lstm_12:v0003")) == "lstm_12:v0003"
    assert parse_ref(CHAMPION).champion and not parse_ref("lstm_12").champion
    refused = {
        "": "no model name",
        ":v1": "no model name",
        "lstm_12:": "no version after ':'",
        "champion:v0001": "the champion alias takes no version",
        "lstm_12:x": "is not v<number>",
        "a:1:2": "is not v<number>",
    }
    for bad, reason in refused.items():
        with pytest.raises(BadReference, match=reason) as exc:
            parse_ref(bad)
        assert str(exc.value).startswith(f"{bad!r} is not NAME, NAME:VERSION or champion: ")
    with pytest.raises(ValueError, match="training makes a new version; name the model"):
        trained_ref("lstm_12:3")


def test_resolve_and_promote_refuse_an_empty_version(root, capsys):
    """``lstm_12:`` was read as ``lstm_12`` (its newest version) by the registry, and refused
    by the server: one parser now, which refuses it everywhere."""
    reg = Registry(root)
    register(reg, "lstm_12")
    with pytest.raises(BadReference, match="no version after ':'"):
        reg.resolve("lstm_12:")
    assert run_cli(["models", "promote", "lstm_12:", "--models", root]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no version after ':'" in err and reg.alias() is None


def test_a_model_to_train_is_a_name_or_the_champions_model(root):
    reg = Registry(root)
    register(reg, "lstm_12")
    with pytest.raises(NotRegistered, match="no champion"):
        reg.model_name(CHAMPION)
    reg.promote("lstm_12")
    assert reg.model_name(CHAMPION) == "lstm_12" and reg.model_name("nn") == "nn"
    with pytest.raises(ValueError, match="training makes a new version"):
        reg.model_name("lstm_12:1")
