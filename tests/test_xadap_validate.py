"""The validation flights (policies.xadap.validate): a seed stream disjoint from the evaluation's."""

import pytest
from test_xadap import random_policy  # pytest puts tests/ on sys.path

from policies.xadap.checkpoint import save_policy
from policies.xadap.outer_loop import TiltPrioritizedLoop
from policies.xadap.validate import CASES, format_rows, validate, validation_seed


def test_validation_seeds_are_disjoint_from_the_evaluation_and_per_case():
    seeds = [validation_seed(i, s) for s in (0, 1) for i in range(len(CASES))]
    assert len(set(seeds)) == len(seeds) and 42 not in seeds
    assert validation_seed(0) == validation_seed(0)  # the same on every call and machine


def test_validate_flies_both_controllers_on_the_stream_trials(tmp_path):
    f = save_policy(tmp_path / "x.pt", random_policy(), TiltPrioritizedLoop(), 0.01)
    rows = validate(f, cases=(("no", "hover", None),), num_trials=2)
    assert [r["controller"] for r in rows] == ["xadap", "geo"]
    assert all(r["seed"] == validation_seed(0) for r in rows)
    assert rows[1]["success_rate"] == 1.0 and rows[1]["pos_rmse_mean"] < 0.2  # geo hovers
    assert "geo" in format_rows(rows)
    with pytest.raises(ValueError, match="vehicle"):
        validate(f, cases=(("no", "hover", "no_such_quad"),), num_trials=1)
