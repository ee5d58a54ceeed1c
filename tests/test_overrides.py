"""Parameter overrides: ``--set section.key=value`` parsing, ``--params FILE`` overlays, their
merge onto params.toml before validation, and the record of what was overridden."""

import dataclasses
import functools
import json
import math
import tomllib

import pytest

from mjdrift.cli.overrides import build_overlay, merge_overlays, parse_assignment, read_overlay
from mjdrift.params import (
    _SECTIONS,
    PARAMS_FILE,
    ParameterError,
    Params,
    check_overlay,
    load_params,
    load_sections,
)

# --- parse_assignment --------------------------------------------------------------------------


@pytest.mark.parametrize("text, expected", [
    ("planner.dwell=0.5", 0.5),
    ("planner.dwell=3", 3),
    ("planner.dwell=-2.5e-1", -0.25),
    ("planner.dwell = 0.5 ", 0.5),
    ("planner.dwell=1_000", 1000),
    ("entry.flag=true", True),
    ("entry.flag=false", False),
    ('entry.mode="fast car"', "fast car"),
    ("entry.mode='x=1'", "x=1"),
    ("entry.list=[1, 2]", [1, 2]),
    ("entry.list=[]", []),
    ("entry.table={a = 1}", {"a": 1}),
    ("entry.mode=fast", "fast"),          # a bare word that is not TOML is text
    ("entry.mode=.5", ".5"),              # not a TOML number: kept as text, rejected on load
    ("entry.mode=a=b", "a=b"),            # only the first '=' splits
    ("entry.mode=1\nextra = 2", "1\nextra = 2"),  # one value, never a second key
    ("my-section.key_2=1", 1),
])
def test_parse_assignment_values(text, expected):
    key, value = parse_assignment(text)
    assert key == tuple(text.partition("=")[0].strip().split("."))
    assert value == expected and type(value) is type(expected)


def test_parse_assignment_example():
    assert parse_assignment("planner.dwell=0.5") == (("planner", "dwell"), 0.5)


@pytest.mark.parametrize("text, why", [
    ("planner.dwell", "no '='"),
    ("", "no '='"),
    ("=0.5", "is not section.key"),
    ("dwell=0.5", "is not section.key"),
    ("planner.=0.5", "is not section.key"),
    (".dwell=0.5", "is not section.key"),
    ("planner.dwell.x=0.5", "is not section.key"),
    ("plan ner.dwell=0.5", "is not section.key"),
    ("planner.dwell=", "no value"),
    ("planner.dwell=   ", "no value"),
])
def test_parse_assignment_malformed(text, why):
    with pytest.raises(ParameterError, match=why) as info:
        parse_assignment(text)
    message = str(info.value)
    assert "\n" not in message
    assert repr(text) in message                      # names the bad text
    assert "section.key=value" in message             # and shows the expected form


# --- no overlay: exactly today's parameters --------------------------------------------------


def test_no_overlay_equals_plain_file():
    today = Params(**load_sections(PARAMS_FILE, _SECTIONS), source=str(PARAMS_FILE))
    for params in (load_params(), load_params(PARAMS_FILE), load_params(overlay=None),
                   load_params(overlay={})):
        assert params == today
        assert params.overrides == () and params.overrides_dict == {}
        assert params.source == str(PARAMS_FILE)
        assert hash(params) == hash(today)


def test_no_overlay_values_are_the_files():
    raw = tomllib.loads(PARAMS_FILE.read_text(encoding="utf-8"))
    params = load_params()
    for name in _SECTIONS:
        section = getattr(params, name)
        assert dataclasses.asdict(section) == {k: float(v) for k, v in raw[name].items()}


def test_build_overlay_empty():
    assert build_overlay(None, []) == {}
    assert load_params(overlay=build_overlay(None, [])) == load_params()


# --- --set onto params.toml ------------------------------------------------------------------


def test_set_overrides_one_value_and_records_it():
    base = load_params()
    params = load_params(overlay=build_overlay(None, ["planner.dwell=0.5", "tyre.friction=3"]))
    assert params.planner.dwell == 0.5
    assert params.tyre.friction == 3.0 and isinstance(params.tyre.friction, float)
    assert params.planner == dataclasses.replace(base.planner, dwell=0.5)
    for name in _SECTIONS.keys() - {"planner", "tyre"}:
        assert getattr(params, name) == getattr(base, name)
    assert params.overrides == (("planner", "dwell", 0.5), ("tyre", "friction", 3.0))
    assert params.overrides_dict == {"planner.dwell": 0.5, "tyre.friction": 3.0}
    assert json.loads(json.dumps(params.overrides_dict)) == params.overrides_dict
    json.dumps(dataclasses.asdict(params))            # the summary's "params" stays JSON-ready
    assert params != base


def test_overrides_sorted_whatever_the_order():
    a = load_params(overlay=build_overlay(None, ["tyre.friction=0.3", "entry.speed=1.0"]))
    b = load_params(overlay=build_overlay(None, ["entry.speed=1.0", "tyre.friction=0.3"]))
    assert a.overrides == b.overrides == (("entry", "speed", 1.0), ("tyre", "friction", 0.3))
    assert a == b and hash(a) == hash(b)


def test_params_with_overrides_are_hashable_cache_keys():
    params = load_params(overlay={"planner": {"dwell": 0.5}})
    again = load_params(overlay={"planner": {"dwell": 0.5}})
    calls = []

    @functools.lru_cache(maxsize=4)
    def compiled(p):
        calls.append(p)
        return p.planner.dwell

    assert compiled(params) == compiled(again) == 0.5
    assert compiled(load_params()) == load_params().planner.dwell
    assert len(calls) == 2
    assert {params: 1}[again] == 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        params.overrides = ()                         # type: ignore[misc]


def test_set_later_wins():
    overlay = build_overlay(None, ["planner.dwell=0.5", "planner.dwell=1.5"])
    assert overlay == {"planner": {"dwell": 1.5}}
    assert load_params(overlay=overlay).planner.dwell == 1.5


@pytest.mark.parametrize("assignment, match", [
    ("plannr.dwell=0.5",
     r"unknown section \[plannr\] \(known: sim, tyre, .*planner, grip, delay_compensation\)"),
    ("planner.dwel=0.5", r"unknown key planner\.dwel \(known keys of \[planner\]: dwell, "),
    ("schema_version.x=2", r"unknown section \[schema_version\]"),
])
def test_set_unknown_names_are_errors(assignment, match):
    with pytest.raises(ParameterError, match=match) as info:
        build_overlay(None, [assignment])
    assert repr(assignment) in str(info.value)


@pytest.mark.parametrize("overlay, match", [
    ({"plannr": {"dwell": 0.5}}, r"unknown section \[plannr\] \(known: sim, "),
    ({"planner": {"dwel": 0.5}}, r"unknown key planner\.dwel \(known keys of \[planner\]: "),
    ({"planner": 0.5}, r"\[planner\] must be a table of keys"),
    ({"planner": {"source": "x"}}, r"unknown key planner\.source"),
    ([("planner", {"dwell": 0.5})], r"expected a table of \[section\] tables"),
])
def test_load_params_rejects_unknown_names(overlay, match):
    with pytest.raises(ParameterError, match=match):
        load_params(overlay=overlay)


@pytest.mark.parametrize("assignment, match", [
    ("planner.dwell=-1", r"params\.toml\[planner\]\.dwell: must be >= 0, got -1\.0"),
    ("planner.init_e_pos=0", r"\[planner\]\.init_e_pos: must be > 0, got 0"),
    ("planner.approach_offset=0.5", r"\[planner\]\.approach_offset: \|0\.5\| exceeds "),
    ("estimation.turn_coupling=2", r"\[estimation\]\.turn_coupling: must be in \[0, 1\]"),
    ("sim.control_dt=0.0015", r"\[sim\]: control_dt \(0\.0015\) must be a whole multiple"),
    ("steering.delay=0.0005", r"\[steering\]\.delay: 0\.0005 s is shorter than one physics"),
    ("planner.dwell=fast", r"\[planner\]\.dwell: expected a number, got 'fast'"),
    ("planner.dwell=true", r"\[planner\]\.dwell: expected a number, got True"),
    ('planner.dwell="0.5"', r"\[planner\]\.dwell: expected a number, got '0\.5'"),
    ("planner.dwell=[1, 2]", r"\[planner\]\.dwell: expected a number, got \[1, 2\]"),
    ("planner.dwell=inf", r"\[planner\]\.dwell: must be finite, got inf"),
    ("planner.dwell=nan", r"\[planner\]\.dwell: must be finite, got nan"),
])
def test_set_values_validated_like_the_file(assignment, match):
    overlay = build_overlay(None, [assignment])       # names fine: values are checked on load
    with pytest.raises(ParameterError, match=match) as info:
        load_params(overlay=overlay)
    (section, key), value = parse_assignment(assignment)
    assert f"(overridden: {section}.{key}={value!r})" in str(info.value)


def test_file_errors_are_not_blamed_on_the_overlay(tmp_path):
    broken = tmp_path / "params.toml"
    broken.write_text(PARAMS_FILE.read_text(encoding="utf-8").replace(
        "dwell = 0.75", "dwell = -0.75"), encoding="utf-8")
    with pytest.raises(ParameterError, match=r"\[planner\]\.dwell: must be >= 0") as info:
        load_params(broken, overlay={"tyre": {"friction": 0.3}})
    assert "overridden" not in str(info.value)
    # an overlay may fix the file's bad value: the merge comes before validation
    assert load_params(broken, overlay={"planner": {"dwell": 0.75}}) == dataclasses.replace(
        load_params(overlay={"planner": {"dwell": 0.75}}), source=str(broken))


def test_overlay_cannot_fill_a_key_missing_from_the_file(tmp_path):
    partial = tmp_path / "params.toml"
    partial.write_text(PARAMS_FILE.read_text(encoding="utf-8").replace(
        "dwell = 0.75", ""), encoding="utf-8")
    with pytest.raises(ParameterError, match=r"\[planner\]: missing key\(s\) dwell"):
        load_params(partial, overlay={"planner": {"dwell": 0.75}})


def test_check_overlay_other_sections():
    @dataclasses.dataclass(frozen=True)
    class Only:
        a: float

    check_overlay({"only": {"a": 1}}, "x", {"only": Only})
    with pytest.raises(ParameterError, match=r"x: unknown key only\.b \(known keys of "
                                             r"\[only\]: a\)"):
        check_overlay({"only": {"b": 1}}, "x", {"only": Only})


# --- --params FILE ---------------------------------------------------------------------------


def _write(tmp_path, text, name="overlay.toml"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_read_overlay_good(tmp_path):
    path = _write(tmp_path, "# shorter dwell\n[planner]\ndwell = 0.5\n\n[entry]\nspeed = 1\n")
    assert read_overlay(path) == {"planner": {"dwell": 0.5}, "entry": {"speed": 1}}
    assert read_overlay(str(path)) == read_overlay(path)
    params = load_params(overlay=build_overlay(path, []))
    assert params.planner.dwell == 0.5 and params.entry.speed == 1.0
    assert params.overrides_dict == {"entry.speed": 1.0, "planner.dwell": 0.5}


def test_read_overlay_schema_version(tmp_path):
    good = _write(tmp_path, "schema_version = 1\n[tyre]\nfriction = 0.3\n")
    assert read_overlay(good) == {"tyre": {"friction": 0.3}}
    bad = _write(tmp_path, "schema_version = 2\n[tyre]\nfriction = 0.3\n", "bad.toml")
    with pytest.raises(ParameterError, match=r"bad\.toml: schema_version is 2, this mjdrift "
                                             r"reads 1"):
        read_overlay(bad)


def test_read_overlay_empty_file_and_empty_section(tmp_path):
    assert read_overlay(_write(tmp_path, "")) == {}
    assert load_params(overlay=read_overlay(_write(tmp_path, "[planner]\n"))) == load_params()


@pytest.mark.parametrize("text, match", [
    ("[plannr]\ndwell = 0.5\n", r"overlay\.toml: unknown section \[plannr\] \(known: sim, "),
    ("[planner]\ndwel = 0.5\n",
     r"overlay\.toml: unknown key planner\.dwel \(known keys of \[planner\]: dwell, "),
    ("dwell = 0.5\n", r"overlay\.toml: unknown section \[dwell\]"),
    ("planner = 0.5\n", r"overlay\.toml: \[planner\] must be a table of keys, got 0\.5"),
    ("[planner.approach]\noffset = 0.1\n", r"overlay\.toml: unknown key planner\.approach"),
])
def test_read_overlay_unknown_names(tmp_path, text, match):
    with pytest.raises(ParameterError, match=match):
        read_overlay(_write(tmp_path, text))


@pytest.mark.parametrize("text, match", [
    ('[planner]\ndwell = "long"\n', r"\[planner\]\.dwell: expected a number, got 'long'"),
    ("[planner]\ndwell = true\n", r"\[planner\]\.dwell: expected a number, got True"),
    ("[planner]\ndwell = -1\n", r"\[planner\]\.dwell: must be >= 0, got -1\.0"),
    ("[settle]\ne_pos = 0.0\n", r"\[settle\]\.e_pos: must be > 0, got 0\.0"),
    ("[sustained]\ncurvature_min = 3.0\n", r"\[sustained\]: curvature_min must be below "),
])
def test_overlay_file_values_validated_like_the_file(tmp_path, text, match):
    overlay = build_overlay(_write(tmp_path, text), [])
    with pytest.raises(ParameterError, match=match) as info:
        load_params(overlay=overlay)
    assert "(overridden: " in str(info.value)


def test_read_overlay_invalid_toml(tmp_path):
    path = _write(tmp_path, "[planner\ndwell = 0.5\n")
    with pytest.raises(ParameterError, match=r"overlay\.toml: not valid TOML") as info:
        read_overlay(path)
    assert str(path) in str(info.value)


def test_read_overlay_undecodable(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes("# vitesse réduite\n[entry]\nspeed = 1.0\n".encode("latin-1"))
    with pytest.raises(ParameterError, match=r"latin1\.toml: not UTF-8 text") as info:
        read_overlay(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("make, message", [(lambda d: d / "missing.toml", "not found"),
                                           (lambda d: d, "is a directory")])
def test_read_overlay_missing_or_not_a_file(tmp_path, make, message):
    path = make(tmp_path)
    with pytest.raises(ParameterError, match=message) as info:
        read_overlay(path)
    assert str(path) in str(info.value)
    with pytest.raises(ParameterError, match=message):
        build_overlay(path, ["planner.dwell=0.5"])


# --- precedence: file < --set, later --set wins ----------------------------------------------


def test_precedence_file_then_set(tmp_path):
    path = _write(tmp_path, "[planner]\ndwell = 0.4\nend_error = 2.0\n[tyre]\nfriction = 0.3\n")
    overlay = build_overlay(path, ["planner.dwell=0.6", "entry.speed=1.0", "planner.dwell=0.7"])
    assert overlay == {"planner": {"dwell": 0.7, "end_error": 2.0}, "tyre": {"friction": 0.3},
                       "entry": {"speed": 1.0}}
    params = load_params(overlay=overlay)
    assert (params.planner.dwell, params.planner.end_error) == (0.7, 2.0)
    assert params.tyre.friction == 0.3 and params.entry.speed == 1.0
    assert params.overrides_dict == {"entry.speed": 1.0, "planner.dwell": 0.7,
                                     "planner.end_error": 2.0, "tyre.friction": 0.3}
    assert read_overlay(path) == {"planner": {"dwell": 0.4, "end_error": 2.0},
                                  "tyre": {"friction": 0.3}}   # the file's own reading unchanged


def test_set_can_fix_a_bad_file_value(tmp_path):
    path = _write(tmp_path, "[planner]\ndwell = -1\n")
    with pytest.raises(ParameterError, match="dwell"):
        load_params(overlay=build_overlay(path, []))
    assert load_params(overlay=build_overlay(path, ["planner.dwell=1"])).planner.dwell == 1.0


def test_merge_overlays_leaves_inputs_alone():
    a = {"planner": {"dwell": 0.4}}
    b = {"planner": {"dwell": 0.6, "end_error": 2.0}, "tyre": {"friction": 0.3}}
    merged = merge_overlays(a, b)
    assert merged == {"planner": {"dwell": 0.6, "end_error": 2.0}, "tyre": {"friction": 0.3}}
    assert a == {"planner": {"dwell": 0.4}} and merged["tyre"] is not b["tyre"]


def test_overridden_values_reach_derived_quantities():
    params = load_params(overlay=build_overlay(None, ["sim.control_dt=0.02"]))
    assert params.sim.substeps == 20
    assert math.isclose(params.sim.control_dt, 0.02)
