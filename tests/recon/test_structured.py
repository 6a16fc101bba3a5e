"""The one reader of structured files: hostile JSON and YAML refused in one line naming the file, never a hang."""

import json

import pytest

from recon.errors import InputError, shown
from recon.io.structured import MAX_DEPTH, check_bounded, parse_json, read_json, read_yaml, stream_json

BOMB = "a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{name}: &{name} [{', '.join([f'*{previous}'] * 10)}]\n" for previous, name in zip("abcdefgh", "bcdefghi")
)  # 10^9 values once expanded, 400 bytes on disk


def test_valid_files_read_as_json_and_yaml_do(tmp_path):
    value = {"frames": [{"file": "a.png", "K": [[1.5, 0, 2], [0, 1.5, 3]]}], "note": "ü"}
    (tmp_path / "a.json").write_text(json.dumps(value), encoding="utf-8")
    assert read_json(tmp_path / "a.json") == value
    (tmp_path / "a.yaml").write_text("shared: &s {lr: 0.1}\nfirst: *s\nsecond: *s\n")
    assert read_yaml(tmp_path / "a.yaml") == {"shared": {"lr": 0.1}, "first": {"lr": 0.1}, "second": {"lr": 0.1}}


@pytest.mark.parametrize(
    "text, message",
    [
        ("[" * 100_000 + "]" * 100_000, "nested deeper"),
        ("[" * (MAX_DEPTH + 1) + "]" * (MAX_DEPTH + 1), "nested deeper"),
        ('{"a": 1', "not valid JSON"),
        (b"\xff\xfe{}", "not UTF-8"),
    ],
)
def test_hostile_json_is_one_input_error_naming_the_file(tmp_path, text, message):
    path = tmp_path / "predictions.json"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(InputError, match=message) as refused:
        read_json(path)
    assert refused.value.path == path
    with pytest.raises(InputError, match=message):
        parse_json(path.read_bytes(), "member.json")


def test_a_streamed_list_gives_what_json_reads_one_element_at_a_time(tmp_path):
    value = {
        "camera_model": "OPENCV",
        "fl_x": 70,
        "w": 64.5,
        "flag": None,
        "applied_transform": [[1, 0], [0, 1]],
        "frames": [{"file_path": "a.png", "m": [[1.5, -2e-3], [0, 1]]}, {"file_path": "ü.png", "extra": {"x": []}}],
    }
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps(value), encoding="utf-8")
    scalars, frames = stream_json(path, "frames")
    assert scalars == {"camera_model": "OPENCV", "fl_x": 70, "w": 64.5, "flag": None}
    assert list(frames) == value["frames"]


@pytest.mark.parametrize(
    "text, message",
    [
        ('{"frames": [' + "[" * 100_000 + "]" * 100_000 + "]}", "nested deeper"),
        ('{"frames": [' + "[" * MAX_DEPTH + "]" * MAX_DEPTH + "]}", "nested deeper"),
        ('{"frames": [{"x": 1, "x": 2}]}', "the key 'x' appears twice"),
        ('{"frames": [], "frames": [{}]}', "the key 'frames' appears twice"),
        ('[{"frames": []}]', "a JSON object was expected"),
        ('{"frames": {"a": 1}}', "no 'frames' list"),
        ('{"frames": [{"a": 1}]', "not valid JSON"),
        ('{"frames": [{"a": 1}]} {}', "not valid JSON"),
        ('{"frames": [{"a": 1e999}]}', "not valid JSON"),
        (b'{"frames": [{"a": "\xff"}]}', "not"),
    ],
)
def test_a_hostile_streamed_file_is_one_input_error_before_any_element(tmp_path, text, message):
    path = tmp_path / "transforms.json"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(InputError, match=message) as refused:
        _, frames = stream_json(path, "frames")
        next(frames)
    assert refused.value.path == path


def test_a_yaml_alias_bomb_and_deep_yaml_are_refused_at_once(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text(BOMB)
    with pytest.raises(InputError, match="expands to more than"):
        read_yaml(path)
    path.write_text("a: " + "[" * 10_000 + "]" * 10_000)
    with pytest.raises(InputError, match="nested deeper"):
        read_yaml(path)
    path.write_text("a: [1, 2\n")
    with pytest.raises(InputError, match="not valid YAML"):
        read_yaml(path)


def test_size_and_missing_files(tmp_path):
    path = tmp_path / "big.json"
    path.write_text("[" + "1," * 1000 + "1]")
    with pytest.raises(InputError, match="more than a file of this kind"):
        read_json(path, max_bytes=100)
    with pytest.raises(InputError, match="no such file"):
        read_json(tmp_path / "absent.json")
    with pytest.raises(InputError, match="a folder"):
        read_json(tmp_path)


def test_the_bounds_walk_a_shared_structure_once_per_use_and_stop_at_the_limit():
    shared = [0] * 10
    for _ in range(9):
        shared = [shared] * 10  # 10^10 uses of one list of ten zeros
    with pytest.raises(InputError, match="expands to more than 100 values"):
        check_bounded(shared, max_values=100)
    check_bounded([[[1]]] * 1000, max_values=None)  # shallow and without a count: fine


def test_a_shown_value_is_short_whatever_it_holds():
    import yaml

    assert len(shown(yaml.safe_load(BOMB))) < 200
    assert len(shown(10**2000)) < 80 and len(shown("x" * 10**6)) < 80
    assert shown(12) == "12" and shown("abc") == "'abc'"
