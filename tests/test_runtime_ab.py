"""benchmarks/runtime_ab.py: variants of the runtime's options named on the command line."""

from __future__ import annotations

import pytest

from tests._benchmarks import load_benchmark

ab = load_benchmark("runtime_ab")


def test_a_variant_sets_the_named_fields_with_their_types() -> None:
    name, opts = ab.parse_variant("w100:overrun_window=100,time_margin=0.2,forecasting=false")
    assert name == "w100"
    assert opts.overrun_window == 100 and isinstance(opts.overrun_window, int)
    assert opts.time_margin == pytest.approx(0.2) and opts.forecasting is False
    default_name, default = ab.parse_variant("mural")
    assert default_name == "mural" and default == ab.RuntimeOptions()


@pytest.mark.parametrize("text, says", [
    ("x:overrun=3", "not FIELD=VALUE"),
    ("x:overrun_window", "not FIELD=VALUE"),
    ("x:overrun_window=ten", "expected int"),
    ("x:forecasting=maybe", "expected bool"),
    ("x:drift_alpha=2", "drift_alpha must be a weight"),
    (":time_margin=0.1", "give a name"),
])
def test_a_bad_variant_says_what_is_wrong(text: str, says: str) -> None:
    with pytest.raises(ValueError, match=says):
        ab.parse_variant(text)


def test_the_command_line_refuses_a_bad_variant_before_any_work(capsys) -> None:
    with pytest.raises(SystemExit):
        ab.main(["--variants", "x:nope=1"])
    assert "not FIELD=VALUE" in capsys.readouterr().err
