import argparse
import dataclasses
from pathlib import Path

import pytest

from stablenode_policy.cli import COMMANDS, build_parser, main
from stablenode_policy.lift.model import LIFT_TRAIN, LiftModelConfig
from stablenode_policy.options import (
    OPTIONS,
    HelpFormatter,
    add_config_options,
    add_options,
    attribute_help,
    config_from_args,
    integer,
    number,
)
from stablenode_policy.train import TrainConfig


@dataclasses.dataclass(frozen=True, kw_only=True)
class _Config:
    """A config for the tests.

    Attributes:
        n: how many. Not more.
        rate, gain: eq. (4)'s :math:`\\alpha` and ``gain``, continued
            on the next line; then more.
        widths: the :class:`~stablenode_policy.nets.MLP` widths.
        name: a name.
        span: low and high.
        flag: a switch.
        limit: at most this.
    """

    n: int = 3
    rate: float = 0.5
    gain: float = 2.0
    widths: tuple[int, ...] = (4, 4)
    name: str = "a"
    span: tuple[float, float] = (-1.0, 1.0)
    flag: bool = False
    limit: float | None = None

    def __post_init__(self):
        if self.n < 1:
            raise ValueError(f"n must be >= 1, got {self.n}")
        if self.rate <= 0:
            raise ValueError(f"rate must be > 0, got {self.rate}")
        if min(self.widths) < 1:
            raise ValueError(f"widths must be >= 1, got {self.widths}")


FIELDS = ("n", "rate", "gain", "widths", "name", "span", "flag", "limit")


def _parser(config=_Config(), **kwargs):
    p = argparse.ArgumentParser(formatter_class=HelpFormatter)
    add_config_options(p, config, FIELDS, choices={"name": ("a", "b")}, **kwargs)
    return p


def test_attribute_help_reads_the_docstring():
    h = attribute_help(_Config)
    assert h["n"] == "how many"
    assert h["rate"] == h["gain"] == "eq. (4)'s alpha and gain, continued on the next line"
    assert h["widths"] == "the MLP widths"
    assert set(h) == set(FIELDS)
    assert attribute_help(TrainConfig)["lr"] == "Adam learning rate"
    assert attribute_help(LiftModelConfig)["samples"] == "points per training trajectory, N_S"


def test_no_flags_give_the_recipe_back():
    recipe = _Config(n=7, widths=(2, 3), limit=4.0)
    args = _parser(recipe).parse_args([])
    assert config_from_args(args, recipe, FIELDS) == recipe
    # train's own parser: no --lr given, the training config's lr comes back
    assert config_from_args(build_parser().parse_args(["train"]), LIFT_TRAIN, ("lr",)) == LIFT_TRAIN


def test_flags_parse_into_the_field_types():
    argv = ["--n", "5", "--rate", "0.25", "--widths", "8", "16", "32", "--name", "b"]
    argv += ["--span", "-2", "3", "--flag", "--limit", "9"]
    c = config_from_args(_parser().parse_args(argv), _Config(), FIELDS)
    assert c == _Config(
        n=5, rate=0.25, widths=(8, 16, 32), name="b", span=(-2.0, 3.0), flag=True, limit=9.0
    )
    assert isinstance(c.widths, tuple) and isinstance(c.n, int)
    args = _parser(_Config(flag=True)).parse_args(["--no-flag"])
    assert config_from_args(args, _Config(flag=True), FIELDS).flag is False


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--n", "0"], ["--n", "n must be >= 1"]),
        (["--n", "1.5"], ["--n", "expected an int"]),
        (["--rate", "-1"], ["--rate", "rate must be > 0"]),
        (["--rate", "x"], ["--rate", "expected a number"]),
        (["--name", "c"], ["--name", "invalid choice"]),
        (["--span", "1"], ["--span", "2 arguments"]),
    ],
)
def test_bad_values_fail_at_parse_time_naming_the_flag(argv, words, capsys):
    with pytest.raises(SystemExit) as e:
        _parser().parse_args(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err


def test_a_refused_sequence_names_its_flag():
    args = _parser().parse_args(["--widths", "3", "0"])
    with pytest.raises(ValueError, match=r"^--widths: widths must be >= 1"):
        config_from_args(args, _Config(), FIELDS)
    args = _parser(flags={"widths": "--hidden"}).parse_args(["--hidden", "0"])
    with pytest.raises(ValueError, match=r"^--hidden: "):
        config_from_args(args, _Config(), FIELDS, flags={"widths": "--hidden"})


def test_unset_fields_default_to_none_and_keep_the_recipe():
    p = _parser(unset=("widths",))
    args = p.parse_args([])
    assert args.widths is None
    assert config_from_args(args, _Config(widths=(9,)), FIELDS).widths == (9,)


def test_unknown_field_and_option():
    with pytest.raises(ValueError, match="no field 'nope'"):
        add_config_options(argparse.ArgumentParser(), _Config(), ("nope",))
    with pytest.raises(KeyError, match="no shared option"):
        add_options(argparse.ArgumentParser(), "nope")
    with pytest.raises(ValueError, match="defaults for flags not added"):
        add_options(argparse.ArgumentParser(), "seed", out="x")


def test_typed_checks():
    assert integer(0)("0") == 0
    with pytest.raises(argparse.ArgumentTypeError, match="an int >= 2, got 1"):
        integer(2)("1")
    with pytest.raises(argparse.ArgumentTypeError, match=r"an int in \[2, 1000\], got 1001"):
        integer(2, 1000)("1001")
    assert number(0, 1)("0.5") == 0.5
    for bad in ("nan", "inf", "-0.1"):
        with pytest.raises(argparse.ArgumentTypeError):
            number(0, 1)(bad)
    with pytest.raises(argparse.ArgumentTypeError, match="positive"):
        number(0, strict=True)("0")


def _subparsers(p=None):
    p = p or build_parser()
    (sub,) = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
    return sub.choices


def _leaf_parsers():
    """Every command's parser, a command with its own subcommands (baseline) by those."""
    for name, parser in _subparsers().items():
        if any(isinstance(a, argparse._SubParsersAction) for a in parser._actions):
            for sub_name, sub in _subparsers(parser).items():
                yield f"{name} {sub_name}", sub
        else:
            yield name, parser


def test_every_option_of_every_command_has_help_and_its_default_shown():
    subs = _subparsers()
    assert set(subs) == set(COMMANDS)
    for name, parser in _leaf_parsers():
        text = parser.format_help()
        for action in parser._actions:
            if not action.option_strings or action.dest == "help":
                continue
            flag = action.option_strings[0]
            assert action.help, f"stablenode {name} {flag} has no help"
            shows = action.default in (None, False) or "default" in action.help
            shows = shows or "(default: " in HelpFormatter(name)._get_help_string(action)
            assert shows, f"stablenode {name} {flag}: its default is not shown"
        assert "(default: " in text


def test_train_defaults_are_the_default_recipe_on_the_lift_training_config():
    """`stablenode train` with no tuning flags trains what `make run` trains: the default
    recipe's settings, and LIFT_TRAIN's and LiftModelConfig's for the rest."""
    from stablenode_policy.cli.train import apply_recipe
    from stablenode_policy.lift.recipes import DEFAULT_RECIPE, LIFT_RECIPES

    args = build_parser().parse_args(["train"])
    assert args.recipe is None and args.steps is None  # not yet filled in
    settings = apply_recipe(args)
    assert settings == LIFT_RECIPES[DEFAULT_RECIPE].resolved() and args.recipe == DEFAULT_RECIPE
    assert args.dataset == Path("runs/datasets/lift_scripted.hdf5")
    assert args.out == Path("runs/lift120")
    fields = ("steps", "lr", "lr_end", "batch_size", "k", "k_end", "seed")
    config = config_from_args(args, LIFT_TRAIN, fields)
    assert config == dataclasses.replace(LIFT_TRAIN, steps=3000, lr_end=3e-4)
    assert (args.lr, args.batch_size, args.k, args.k_end) == (3e-3, 40, 15, 15)
    model = LiftModelConfig()
    assert (args.gripper, args.context_dims) == ("learned", 4)
    assert (args.samples, args.alpha, args.s) == (model.samples, model.alpha, model.s)
    assert args.nominal_hidden == model.nominal_hidden and args.channels is None


def test_shared_flags_agree_across_commands(capsys):
    """A flag shared by several commands parses and checks the same way in each."""
    subs = _subparsers()
    for name, option in OPTIONS.items():
        actions = [a for p in subs.values() for a in p._actions if option.flag in a.option_strings]
        kinds = {(type(a).__name__, a.nargs, getattr(a.type, "__name__", None)) for a in actions}
        assert len(kinds) <= 1, (name, kinds)
    for command in ("collect", "evaluate"):
        assert main([command, "--rect", "0", "0.02"]) == 2
        assert "argument --rect: must be a positive finite number" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["lasa-region", "lasa-two"])
@pytest.mark.parametrize(
    "bad, message",
    [
        (("--points", "1"), "argument --points: must be an int in [2, 1000], got 1"),
        (("--steps", "-1"), "argument --steps: must be an int >= 0, got -1"),
        (("--lr", "0"), "argument --lr: must be a positive finite number, got 0.0"),
    ],
)
def test_recipe_flags_of_the_data_plane_commands(command, bad, message, tmp_path, capsys):
    assert main([command, *bad, "--out", str(tmp_path)]) == 2
    assert message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
