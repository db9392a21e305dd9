from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal, Optional

import pytest

from core.config_io import (
    ConfigError,
    config_hash,
    doc,
    dump_yaml,
    field_help,
    from_dict,
    load_config,
    to_dict,
)


@dataclass
class Inner:
    c: int = 1
    tag: str = "x"


@dataclass
class Middle:
    b: Inner = field(default_factory=Inner)
    depth: int = 2


@dataclass
class Model:
    preset: Literal["small", "large"] = doc("small", "model size preset")
    pretrained: Optional[str] = doc(None, "checkpoint to start from")
    dim: int = doc(64, "hidden width")
    heads: int = 4

    def __post_init__(self) -> None:
        if self.dim % self.heads:
            raise ValueError(f"dim={self.dim} is not divisible by heads={self.heads}")


@dataclass
class Train:
    lr: float = doc(1e-5, "peak learning rate")
    steps: int = 100
    bf16: bool = True
    seed: int | None = None
    milestones: list[int] = doc(factory=lambda: [10, 20], help="lr decay steps")
    betas: tuple[float, ...] = (0.9, 0.999)
    crop: tuple[int, str] = (8, "center")
    loss_weights: dict[str, float] = field(default_factory=lambda: {"l1": 1.0, "edge": 0.5})


@dataclass
class Cfg:
    name: str = doc("run", "run name")
    model: Model = field(default_factory=Model)
    train: Train = field(default_factory=Train)
    a: Middle = field(default_factory=lambda: Middle(depth=5))
    extra: Optional[Inner] = None
    stages: list[Inner] = field(default_factory=list)


@dataclass
class Required:
    path: str
    n: int = 0


def write(tmp_path, text: str):
    p = tmp_path / "cfg.yaml"
    p.write_text(text)
    return str(p)


def error(argv, cls=Cfg) -> str:
    with pytest.raises(ConfigError) as e:
        load_config(cls, argv)
    return str(e.value)


# ---------------------------------------------------------------- layering


def test_defaults_only():
    assert load_config(Cfg, []) == Cfg()


def test_override_beats_yaml_beats_default(tmp_path):
    path = write(tmp_path, "train:\n  lr: 0.1\n  steps: 7\n")
    cfg = load_config(Cfg, ["--config", path, "train.lr=0.5"])
    assert cfg.train.lr == 0.5  # override
    assert cfg.train.steps == 7  # yaml
    assert cfg.train.bf16 is True  # default
    assert load_config(Cfg, [f"--config={path}"]).train.lr == 0.1


def test_base_file_is_merged_under_the_child(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "root.yaml").write_text("name: root\ntrain:\n  lr: 0.1\n  steps: 7\n")
    (tmp_path / "sub" / "mid.yaml").write_text("base: ../root.yaml\ntrain:\n  steps: 9\n")
    (tmp_path / "sub" / "leaf.yaml").write_text("base: mid.yaml\nmodel:\n  dim: 128\n")
    cfg = load_config(Cfg, ["--config", str(tmp_path / "sub" / "leaf.yaml"), "train.lr=0.3"])
    assert (cfg.name, cfg.train.lr, cfg.train.steps, cfg.model.dim) == ("root", 0.3, 9, 128)


def test_base_errors_name_the_file(tmp_path):
    (tmp_path / "a.yaml").write_text("base: b.yaml\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    assert "cycle" in error(["--config", str(tmp_path / "a.yaml")])
    (tmp_path / "c.yaml").write_text("base: missing.yaml\n")
    message = error(["--config", str(tmp_path / "c.yaml")])
    assert "missing.yaml" in message and "file not found" in message
    (tmp_path / "d.yaml").write_text("base: 3\n")
    assert "base" in error(["--config", str(tmp_path / "d.yaml")])


def test_nested_override_and_factory_defaults_kept(tmp_path):
    cfg = load_config(Cfg, ["a.b.c=3"])
    assert cfg.a.b.c == 3
    assert cfg.a.depth == 5  # from the parent's default_factory, not Middle's class default
    path = write(tmp_path, "a:\n  b:\n    tag: y\n")
    cfg = load_config(Cfg, ["--config", path, "a.b.c=4"])
    assert (cfg.a.b.c, cfg.a.b.tag, cfg.a.depth) == (4, "y", 5)


def test_override_value_parsing():
    cfg = load_config(
        Cfg,
        ["train.lr=1e-4", "train.milestones=[1,2,3]", "name=foo", "model.pretrained=null", "train.bf16=false"],
    )
    assert cfg.train.lr == pytest.approx(1e-4) and isinstance(cfg.train.lr, float)
    assert cfg.train.milestones == [1, 2, 3]
    assert cfg.name == "foo"
    assert cfg.model.pretrained is None
    assert cfg.train.bf16 is False


def test_text_fields_keep_unquoted_scalars():
    cfg = load_config(Cfg, ["name=2024", "model.pretrained=1.5", "extra.tag=on"])
    assert (cfg.name, cfg.model.pretrained, cfg.extra.tag) == ("2024", "1.5", "on")


def test_optional_dataclass_created_by_override():
    cfg = load_config(Cfg, ["extra.c=9"])
    assert cfg.extra == Inner(c=9)


def test_dict_override_adds_to_defaults(tmp_path):
    cfg = load_config(Cfg, ["train.loss_weights.lpips=0.1"])
    assert cfg.train.loss_weights == {"l1": 1.0, "edge": 0.5, "lpips": 0.1}
    path = write(tmp_path, "train:\n  loss_weights: {l1: 2}\n")
    cfg = load_config(Cfg, ["--config", path, "train.loss_weights.edge=3"])
    assert cfg.train.loss_weights == {"l1": 2.0, "edge": 3.0}  # YAML replaced the default dict


def test_later_override_wins():
    assert load_config(Cfg, ["train.steps=1", "train.steps=2"]).train.steps == 2


# ---------------------------------------------------------------- types


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("train.lr", 1, 1.0),
        ("train.lr", "1e-5", 1e-5),
        ("train.steps", 5, 5),
        ("train.bf16", False, False),
        ("train.seed", None, None),
        ("train.seed", 3, 3),
        ("train.milestones", [], []),
        ("train.betas", [0.5, 1], (0.5, 1.0)),
        ("train.crop", [4, "random"], (4, "random")),
        ("model.preset", "large", "large"),
        ("stages", [{"c": 2}, {}], [Inner(c=2), Inner()]),
    ],
)
def test_accepted_values(key, value, expected):
    section, _, name = key.rpartition(".")
    d = {section: {name: value}} if section else {name: value}
    cfg = from_dict(Cfg, d)
    got = getattr(getattr(cfg, section), name) if section else getattr(cfg, name)
    assert got == expected and type(got) is type(expected)


@pytest.mark.parametrize(
    ("d", "message"),
    [
        ({"train": {"lr": "abc"}}, "train.lr: expected float, got 'abc'"),
        ({"train": {"lr": True}}, "train.lr: expected float, got True"),
        ({"train": {"steps": True}}, "train.steps: expected int, got True"),
        ({"train": {"steps": 1.5}}, "train.steps: expected int, got 1.5"),
        ({"train": {"steps": "3"}}, "train.steps: expected int, got '3'"),
        ({"train": {"bf16": 1}}, "train.bf16: expected bool, got 1"),
        ({"name": 3}, "name: expected str, got 3"),
        ({"train": {"seed": "x"}}, "train.seed: expected int | None, got 'x'"),
        ({"train": {"milestones": [1, "a"]}}, "train.milestones[1]: expected int, got 'a'"),
        ({"train": {"milestones": 3}}, "train.milestones: expected list[int], got 3"),
        ({"train": {"betas": "0.9"}}, "train.betas: expected tuple[float, ...], got '0.9'"),
        ({"train": {"crop": [1]}}, "train.crop: expected 2 items, got 1"),
        ({"train": {"loss_weights": {"l1": "x"}}}, "train.loss_weights.l1: expected float, got 'x'"),
        ({"train": {"loss_weights": [1]}}, "train.loss_weights: expected dict[str, float], got [1]"),
        ({"train": {"loss_weights": {1: 1.0}}}, "train.loss_weights (key 1): expected str, got 1"),
        ({"model": {"preset": "huge"}}, "model.preset: expected one of 'small', 'large', got 'huge'"),
        ({"model": 3}, "model: expected a mapping for Model, got 3"),
        ({"model": None}, "model: expected a mapping for Model, got None"),
        ({"stages": [{"c": "z"}]}, "stages[0].c: expected int, got 'z'"),
    ],
)
def test_rejected_values(d, message):
    with pytest.raises(ConfigError) as e:
        from_dict(Cfg, d)
    assert str(e.value) == message


@dataclass
class Unions:
    mode: Literal["a", "b"] | None = None
    ids: list[int] | None = None
    inner: Optional[Inner] = None
    either: int | str = 0


@pytest.mark.parametrize(
    ("d", "message"),
    [
        ({"mode": "z"}, "mode: expected Literal['a', 'b'] | None, got 'z'"),
        ({"ids": 3}, "ids: expected list[int] | None, got 3"),
        ({"ids": [1, "x"]}, "ids[1]: expected int, got 'x'"),
        ({"inner": {"q": 1}}, "inner.q: unknown key (known: c, tag)"),
        ({"either": 1.5}, "either: expected int | str, got 1.5"),
    ],
)
def test_union_errors_keep_the_useful_detail(d, message):
    with pytest.raises(ConfigError) as e:
        from_dict(Unions, d)
    assert str(e.value) == message


def test_union_accepts_any_arm():
    assert from_dict(Unions, {"either": "s", "mode": None}) == Unions(either="s")
    assert from_dict(Unions, {"either": 2, "mode": "b"}) == Unions(mode="b", either=2)


def test_unknown_keys():
    msg = error(["foo=1"])
    assert msg.startswith("foo: unknown key (known: name, model, train, a, extra, stages)")
    msg = error(["model.dimm=1"])
    assert msg == "model.dimm: unknown key (known: preset, pretrained, dim, heads); did you mean 'dim'?"
    with pytest.raises(ConfigError, match=r"^a\.b\.x: unknown key"):
        from_dict(Cfg, {"a": {"b": {"x": 1}}})


def test_unknown_keys_in_yaml(tmp_path):
    assert error(["--config", write(tmp_path, "bogus: 1\n")]).startswith("bogus: unknown key")
    assert error(["--config", write(tmp_path, "train:\n  lrr: 1\n")]).startswith("train.lrr: unknown key")


def test_override_into_scalar_refused():
    assert error(["train.lr.x=1"]) == "train.lr: is float, has no sub-key to set in train.lr.x"


def test_literal_override_error_lists_allowed():
    assert error(["model.preset=tiny"]) == "model.preset: expected one of 'small', 'large', got 'tiny'"


def test_missing_required_field():
    with pytest.raises(ConfigError, match=r"^path: missing required value$"):
        load_config(Required, ["n=1"])
    assert load_config(Required, ["path=/x"]) == Required(path="/x")


def test_post_init_error_becomes_config_error():
    assert error(["model.dim=10"]) == "model: dim=10 is not divisible by heads=4"


def test_future_annotations_are_resolved():
    # this module uses `from __future__ import annotations`, so every hint is a string
    assert isinstance(Train.__annotations__["lr"], str)
    assert load_config(Cfg, ["train.seed=4"]).train.seed == 4


# ---------------------------------------------------------------- argv and files


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--lr=1"], "--lr=1: expected a key=value override (e.g. optim.lr=1e-4) or --config FILE"),
        (["train.lr"], "train.lr: expected a key=value override (e.g. optim.lr=1e-4) or --config FILE"),
        (["=3"], "=3: expected a key=value override (e.g. optim.lr=1e-4) or --config FILE"),
        (["a..b=3"], "a..b=3: expected a key=value override (e.g. optim.lr=1e-4) or --config FILE"),
        (["--config"], "--config: missing file argument"),
        (["--config="], "--config: missing file argument"),
        (["--config", "a.yaml", "--config", "b.yaml"], "--config: given more than once"),
        (["train.milestones=[1,2"], "train.milestones: cannot parse value '[1,2' ("),
    ],
)
def test_bad_argv(argv, message):
    assert error(argv).startswith(message)


def test_missing_file(tmp_path):
    missing = tmp_path / "x.yaml"
    assert error(["--config", str(missing)]) == f"--config {missing}: file not found"
    assert error(["--config", str(tmp_path)]).endswith("is a directory, expected a YAML file")


def test_yaml_syntax_error_has_line(tmp_path):
    path = write(tmp_path, "train:\n  lr: 1\n  steps: [1, 2\nname: x\n")
    msg = error(["--config", path])
    assert msg.startswith(f"--config {path}: invalid YAML at line ")
    assert "\n" not in msg
    path = write(tmp_path, "a: 1\n b: 2\n")
    assert "at line 2" in error(["--config", path])


@pytest.mark.parametrize("text", ["- 1\n- 2\n", "just a string\n", "3\n"])
def test_non_mapping_yaml(tmp_path, text):
    path = write(tmp_path, text)
    assert error(["--config", path]).startswith(f"--config {path}: top level must be a mapping")


def test_empty_yaml_means_defaults(tmp_path):
    assert load_config(Cfg, ["--config", write(tmp_path, "# nothing\n")]) == Cfg()


# ---------------------------------------------------------------- output


def custom() -> Cfg:
    return load_config(
        Cfg,
        [
            "name=null",
            "model.preset=large",
            "train.lr=3e-4",
            "train.betas=[0.8, 0.95]",
            "train.seed=7",
            "extra.tag=yes",
            "stages=[{c: 3}, {tag: b}]",
        ],
    )


def test_to_dict_is_plain():
    d = to_dict(custom())
    assert d["train"]["betas"] == [0.8, 0.95]
    assert d["stages"] == [{"c": 3, "tag": "x"}, {"c": 1, "tag": "b"}]
    assert d["name"] == "null"
    assert to_dict(Cfg())["extra"] is None


def test_dump_load_round_trip(tmp_path):
    for cfg in (Cfg(), custom()):
        out = tmp_path / "run" / "config.yaml"
        dump_yaml(cfg, out)
        assert load_config(Cfg, ["--config", str(out)]) == cfg


def test_config_hash_stable_and_exclusion():
    h = config_hash(Cfg())
    assert h == config_hash(Cfg()) == config_hash(load_config(Cfg, ["train.lr=1e-5"]))
    assert len(h) == 16 and int(h, 16) >= 0
    changed = dataclasses.replace(Cfg(), train=Train(steps=999))
    assert config_hash(changed) != h
    assert config_hash(changed, exclude=("train.steps",)) == config_hash(Cfg(), exclude=("train.steps",))
    assert config_hash(Cfg(), exclude=("train.steps",)) != h
    assert config_hash(Cfg(), exclude=("no.such.key", "extra.c")) == h


def test_field_help():
    helps = field_help(Cfg)
    assert helps["train.lr"] == "peak learning rate"
    assert helps["model.preset"] == "model size preset"
    assert helps["train.milestones"] == "lr decay steps"
    assert helps["train.steps"] == ""
    assert helps["extra.c"] == ""  # Optional[dataclass] is walked too
    assert "a.b.c" in helps and "stages" in helps


def test_doc_builds_fields():
    f = {f.name: f for f in dataclasses.fields(Train)}
    assert f["lr"].default == 1e-5 and f["lr"].metadata["help"] == "peak learning rate"
    assert Train().milestones == [10, 20] and Train().milestones is not Train().milestones


# ---------------------------------------------------------------- CLI


def test_a_command_loading_a_config_says_a_config_error_in_one_line_and_exits_2(capsys):
    from core.cli import refusing

    main = refusing()(lambda argv: load_config(Cfg, argv).train.steps)
    assert main(["train.steps=3"]) == 3
    assert main(["train.lr=abc"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err == "error: train.lr: expected float, got 'abc'\n"
