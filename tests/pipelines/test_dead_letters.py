"""Dead letters on disk: the one writer (pipelines/dead_letters.py), its file and its rows."""

from __future__ import annotations

import os

import pyarrow.parquet as pq

from pipelines.dead_letters import WHOLE_FILE, dead_letter, letters_file, write_letters


def test_dead_letters_round_trip(tmp_path):
    root = str(tmp_path)
    source = "gs://bucket/training_0000.tar"
    letters = [
        dead_letter(source, 3, "read", "bad CRC", "seg1"),
        dead_letter(source, WHOLE_FILE, "parse", "truncated", None),
    ]
    write_letters(root, source, letters)
    path = letters_file(root, source)
    name = os.path.basename(path)
    assert name.startswith("gs___bucket_training_0000_tar~") and name.endswith(".parquet")
    assert os.path.dirname(path) == os.path.join(root, "dead_letters")
    assert pq.read_table(path).to_pydict() == {
        "source": [source, source],
        "record_index": [3, -1],
        "segment": ["seg1", None],
        "stage": ["read", "parse"],
        "reason": ["bad CRC", "truncated"],
    }

    write_letters(root, source, [])
    assert pq.read_table(path).num_rows == 0  # a clean rerun clears the old letters
    write_letters(root, "clean", [])
    assert not os.path.exists(letters_file(root, "clean"))  # and a clean name writes no file
