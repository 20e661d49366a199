"""The retraining log names the right versions and counts challengers across the cycle
(issue 20, item 12)."""

from types import SimpleNamespace

from retraining import cycle
from retraining.runs import Run


def _run(**kw) -> Run:
    return Run("r1", "manual", "2026-01-01T00:00:00Z", "{}", "c", **kw)


def test_a_rejection_names_the_challengers_not_the_champion_that_stays():
    """It read ``rejected lightgbm:v0001``: the champion, not the rejected lightgbm:v0002."""
    run = _run(decision="rejected", challengers="lstm_12:v0003,lightgbm:v0002",
               champion_before="lightgbm:v0001", champion_after="lightgbm:v0001")  # fmt: skip
    assert cycle.outcome(run) == (
        "rejected lstm_12:v0003, lightgbm:v0002: champion lightgbm:v0001 stays"
    )
    run = _run(decision="promoted", challengers="lstm_12:v0003,lightgbm:v0002",
               champion_before="lightgbm:v0001", champion_after="lstm_12:v0003")  # fmt: skip
    assert cycle.outcome(run) == "promoted lstm_12:v0003 (champion was lightgbm:v0001)"


class _Registry:
    def versions(self, name):
        return []


def test_each_challenger_is_trained_as_k_of_all_the_challengers():
    """The count restarted per challenger: ``model 1/1 lstm_12``, then ``model 1/1 lightgbm``."""
    positions = []
    session = SimpleNamespace(
        config=SimpleNamespace(model_dump=lambda mode: {}),
        dataset=SimpleNamespace(dataset_id="d1"),
        train=lambda name, position=(1, 1): positions.append((name, position)) or name,
    )
    done = []
    entries = cycle.train_challengers(
        session, _Registry(), ["lstm_12", "lightgbm"], None, lambda n, e: done.append(n)
    )
    assert positions == [("lstm_12", (1, 2)), ("lightgbm", (2, 2))]
    assert entries == [("lstm_12", False), ("lightgbm", False)] and done == ["lstm_12", "lightgbm"]
