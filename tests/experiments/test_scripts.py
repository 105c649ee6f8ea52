"""experiments.scripts: flags from a dataclass's fields, its own checks as usage errors; CSV rows."""

from dataclasses import dataclass

import pytest

from experiments.scripts import parse_dataclass, write_rows


@dataclass
class _Args:
    count: int = 2
    rate: float = 0.5
    names: tuple[str, ...] = ("a",)
    seeds: tuple[int, ...] = (0,)
    shield: bool = True

    def __post_init__(self):
        if self.count < 1:
            raise ValueError(f"count must be positive, got {self.count}")


def test_flags_follow_the_fields_and_their_types():
    args = parse_dataclass(_Args, ["--count", "3", "--names", "x", "y", "--seeds", "4", "5", "--no-shield"], "t")
    assert args == _Args(count=3, rate=0.5, names=("x", "y"), seeds=(4, 5), shield=False)
    assert parse_dataclass(_Args, [], "t") == _Args()


def test_a_refused_value_is_a_usage_error_naming_it(capsys):
    with pytest.raises(SystemExit):
        parse_dataclass(_Args, ["--count", "0"], "t")
    assert "count must be positive, got 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_dataclass(_Args, ["--seeds", "x"], "t")


def test_rows_keep_every_key_in_first_seen_order(tmp_path):
    write_rows(tmp_path / "p.csv", [{"a": 1}, {"a": 2, "b": 3}])
    assert (tmp_path / "p.csv").read_text().splitlines() == ["a,b", "1,", "2,3"]
