"""The registry: versions appear whole or not at all, references resolve, the champion alias."""

import json
import multiprocessing as mp
import os

import pytest

from training.registry import (
    CHAMPION,
    BadReference,
    ModelRef,
    NotRegistered,
    Registry,
    parse_ref,
    trained_ref,
)


def register(reg: Registry, name: str, dataset: str = "d1", **meta):
    with reg.draft(name) as d:
        with open(d.checkpoint, "wb") as f:
            f.write(b"weights")
        return reg.commit(d, {"dataset_id": dataset, "options": {"quick": True}} | meta)


def test_a_draft_is_invisible_until_committed(tmp_path):
    reg = Registry(str(tmp_path))
    with reg.draft("nn") as d:
        open(d.checkpoint, "wb").close()
        assert reg.versions("nn") == [] and reg.names() == []
        e = reg.commit(d, {"dataset_id": "d1"})
    assert [v.version for v in reg.versions("nn")] == ["v0001"]
    meta = e.meta()
    assert meta["version"] == "v0001" and meta["model"] == "nn" and meta["created_at"]
    assert set(os.listdir(tmp_path / "nn")) == {"v0001", ".lock"}  # no staging folder left


def test_a_failed_registration_leaves_nothing(tmp_path):
    reg = Registry(str(tmp_path))
    with pytest.raises(RuntimeError):
        with reg.draft("nn") as d:
            open(d.checkpoint, "wb").close()
            raise RuntimeError("killed while writing")
    assert reg.versions("nn") == []
    assert [p for p in os.listdir(tmp_path / "nn") if not p.startswith(".lock")] == []


def _commit_many(root: str, n: int) -> None:
    reg = Registry(root)
    for _ in range(n):
        register(reg, "lstm_12")


def test_concurrent_trainers_get_distinct_versions(tmp_path):
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_commit_many, args=(str(tmp_path), 5)) for _ in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    assert [p.exitcode for p in procs] == [0, 0, 0]
    versions = [e.version for e in Registry(str(tmp_path)).versions("lstm_12")]
    assert versions == [f"v{i:04d}" for i in range(1, 16)]
    assert sorted(e.meta()["version"] for e in Registry(str(tmp_path)).versions("lstm_12")) == (
        versions
    )


def test_resolve_name_version_and_champion(tmp_path):
    reg = Registry(str(tmp_path))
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


def test_promotion_replaces_the_alias_file_atomically(tmp_path):
    reg = Registry(str(tmp_path))
    register(reg, "nn")
    reg.promote("nn")
    before = os.stat(reg.alias_path()).st_ino
    register(reg, "nn")
    reg.promote("nn")
    assert os.stat(reg.alias_path()).st_ino != before  # a new file renamed over, not rewritten
    assert json.load(open(reg.alias_path()))["version"] == "v0002"
    leftovers = [f for f in os.listdir(os.path.dirname(reg.alias_path())) if ".tmp-" in f]
    assert leftovers == []


def run_cli(argv):
    from drivecast.cli import main  # the dispatcher prints a verb's UsageError (exit 2)

    return main(argv)


def test_models_list_marks_the_champion_and_has_a_header(tmp_path, capsys):
    reg = Registry(str(tmp_path))
    register(reg, "nn")
    e = register(reg, "lstm_12")
    with open(os.path.join(e.path, "metrics.json"), "w") as f:
        json.dump({"mae_x": 0.25, "mae_y": 0.125}, f)
    reg.promote("lstm_12")  # the verb's checks: tests/training/test_train_cli.py
    assert run_cli(["models", "list", "--models-dir", str(tmp_path)]) == 0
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


def test_promoting_an_unknown_model_is_one_line(tmp_path, capsys):
    assert run_cli(["models", "promote", "nope", "--models-dir", str(tmp_path)]) == 2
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


def test_resolve_and_promote_refuse_an_empty_version(tmp_path, capsys):
    """``lstm_12:`` was read as ``lstm_12`` (its newest version) by the registry, and refused
    by the server: one parser now, which refuses it everywhere."""
    reg = Registry(str(tmp_path))
    register(reg, "lstm_12")
    with pytest.raises(BadReference, match="no version after ':'"):
        reg.resolve("lstm_12:")
    assert run_cli(["models", "promote", "lstm_12:", "--models", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no version after ':'" in err and reg.alias() is None


def test_a_model_to_train_is_a_name_or_the_champions_model(tmp_path):
    reg = Registry(str(tmp_path))
    register(reg, "lstm_12")
    with pytest.raises(NotRegistered, match="no champion"):
        reg.model_name(CHAMPION)
    reg.promote("lstm_12")
    assert reg.model_name(CHAMPION) == "lstm_12" and reg.model_name("nn") == "nn"
    with pytest.raises(ValueError, match="training makes a new version"):
        reg.model_name("lstm_12:1")
