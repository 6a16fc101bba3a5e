"""recon.streamed_json against json.loads: the same members and items, at every chunk size, and the same refusals."""

import json
import random

import pytest

import recon.streamed_json as streamed_json
from recon.streamed_json import iter_json_items, read_json_members


def random_value(rng: random.Random, depth: int = 0):
    roll = rng.random()
    if depth > 3 or roll < 0.35:
        scalars = [rng.random() * 10 ** rng.randint(-8, 8), rng.randint(-(10**9), 10**9), 1e300, -0.0, 5e-324]
        scalars += [f'q"\\u{rng.random()}', "\u00e9\U0001f600", True, False, None]
        return rng.choice(scalars)
    if roll < 0.7:
        return [random_value(rng, depth + 1) for _ in range(rng.randint(0, 4))]
    return {f"k{i}": random_value(rng, depth + 1) for i in range(rng.randint(0, 4))}


@pytest.mark.parametrize("chunk", [1, 2, 3, 7, 1 << 16])
def test_members_and_items_are_what_json_loads_reads(tmp_path, monkeypatch, chunk):
    monkeypatch.setattr(streamed_json, "CHUNK_CHARS", chunk)
    rng = random.Random(chunk)
    path = tmp_path / "t.json"
    for _ in range(60):
        document = {f"head{i}": random_value(rng) for i in range(rng.randint(0, 3))}
        if rng.random() < 0.9:  # a list, most often; sometimes not a list at all
            document["frames"] = [random_value(rng) for _ in range(rng.randint(0, 5))]
            if rng.random() < 0.15:
                document["frames"] = random_value(rng)
        document.update({f"tail{i}": random_value(rng) for i in range(rng.randint(0, 2))})
        path.write_text(json.dumps(document, indent=rng.choice([None, 2]), ensure_ascii=rng.random() < 0.5))
        expected = json.loads(path.read_text())
        streamed = isinstance(expected.get("frames"), list)
        members, count = read_json_members(path, "frames")
        others = {k: v for k, v in expected.items() if not (k == "frames" and streamed)}
        assert members == others and list(members) == list(others)
        assert count == (len(expected["frames"]) if streamed else None)
        assert list(iter_json_items(path, "frames")) == (expected["frames"] if streamed else [])


def test_a_number_split_across_chunks_is_read_whole(tmp_path, monkeypatch):
    monkeypatch.setattr(streamed_json, "CHUNK_CHARS", 1)
    (tmp_path / "t.json").write_text('{"fl_x": 1234.5e-1, "frames": [12, -0.25E+2]}')
    assert read_json_members(tmp_path / "t.json", "frames") == ({"fl_x": 123.45}, 2)
    assert list(iter_json_items(tmp_path / "t.json", "frames")) == [12, -25.0]


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "expected '{' at character 0"),
        ("[1]", "expected '{'"),
        ('{"a": 1,}', "Expecting value at character 8"),
        ('{"a": 1} x', "extra data after the object at character 9"),
        ('{"a": 1, "a": 2}', "the key 'a' appears twice"),
        ('{"frames": [1 2]}', "expected ',' or ']' at character 14"),
        ('{"frames": [{"a": 1}', "expected ',' or ']'"),
        ('{"a": 1.}', "expected ',' or '}'"),
        ('{"a": tru}', "Expecting value at character 6"),
        ("{1: 2}", "expected a string key"),
        ('\ufeff{"a": 1}', "expected '{'"),
    ],
)
def test_damaged_json_is_refused_with_where(tmp_path, monkeypatch, text, message):
    for chunk in (1, 1 << 16):
        monkeypatch.setattr(streamed_json, "CHUNK_CHARS", chunk)
        (tmp_path / "t.json").write_text(text, encoding="utf-8")
        with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
            read_json_members(tmp_path / "t.json", "frames")
        with pytest.raises(ValueError):
            list(iter_json_items(tmp_path / "t.json", "frames"))


def test_not_utf8_is_a_value_error(tmp_path):
    (tmp_path / "t.json").write_bytes(b'{"a": "\xff"}')
    with pytest.raises(UnicodeDecodeError):
        read_json_members(tmp_path / "t.json", "frames")
