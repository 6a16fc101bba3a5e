"""The page's own logic without a browser: the known-depth field, and each session's files."""

import pytest

pytest.importorskip("gradio", reason="recon-app needs Gradio (pip install 'geowizard-recon[app]')")

from recon.app.page import Sessions, parse_anchor
from recon.errors import InputError


def test_the_known_depth_field():
    assert parse_anchor("") is None and parse_anchor("   ") is None
    assert parse_anchor(" 240 320  2.5 ") == (240.0, 320.0, 2.5)
    for text in ("240 320", "a b c", "1 2 3 4"):
        with pytest.raises(InputError, match="ROW COL METRES"):
            parse_anchor(text)


def test_a_session_keeps_only_its_last_run_and_closing_removes_its_results_and_uploads(tmp_path):
    sessions = Sessions(tmp_path / "cache")
    upload = tmp_path / "cache" / "gradio-upload-3f2a" / "photo.jpg"
    upload.parent.mkdir(parents=True)
    upload.write_bytes(b"jpeg")
    elsewhere = tmp_path / "user" / "photo.jpg"  # a path from outside the cache is never removed
    elsewhere.parent.mkdir()
    elsewhere.write_bytes(b"jpeg")
    first = sessions.new_run("abc123", [str(upload), str(elsewhere)])
    (first / "mesh.glb").write_bytes(b"glb")
    second = sessions.new_run("abc123")
    assert second.is_dir() and not first.exists()
    other = sessions.new_run("other")
    sessions.close("abc123")
    assert not second.parent.exists() and not upload.exists() and not upload.parent.exists()
    assert elsewhere.exists()
    assert other.is_dir()  # another session's files stay
    assert sessions.new_run("../../etc").parent == tmp_path / "cache" / "sessions" / "etc"  # an id is never a path


def test_a_file_input_gives_the_uploaded_path_and_leaves_no_file_behind(tmp_path, monkeypatch):
    """Gradio's own File preprocessing leaves an empty temporary file in its cache per file per run."""
    import gradio as gr
    from gradio.data_classes import FileData

    from recon.app.page import file_input

    cache = tmp_path / "cache"
    upload = cache / "3f2a" / "holiday.png"
    upload.parent.mkdir(parents=True)
    upload.write_bytes(b"png")
    monkeypatch.setenv("GRADIO_TEMP_DIR", str(cache))
    files = lambda: sorted(p for p in cache.rglob("*") if p.is_file())
    gr.File(label="Photo").preprocess(FileData(path=str(upload)))
    assert len(files()) == 2  # the control: Gradio's own input left an empty file
    for stray in files():
        if stray != upload:
            stray.unlink()
    photo = file_input(label="Photo", file_types=["image"])
    assert photo.preprocess(FileData(path=str(upload))) == str(upload)
    assert files() == [upload]
    (cache / "3f2a" / "notes.txt").write_text("text")
    with pytest.raises(gr.Error, match="Photo: upload a file of the types image"):
        photo.preprocess(FileData(path=str(cache / "3f2a" / "notes.txt")))


def test_the_server_listens_on_this_machine_only_unless_told():
    from recon.app.cli import build_parser

    args = build_parser().parse_args([])
    assert (args.host, args.port, args.share, args.workers) == ("127.0.0.1", 7860, False, 1)
    assert args.max_upload_mb > 0 and args.max_pixels > 0 and args.time_limit > 0


def test_an_empty_number_field_is_the_default_and_a_bad_one_names_the_field():
    from recon.app.job import PAGE_LABELS, page_number

    label = PAGE_LABELS["--median-depth"]
    assert page_number("", label) is None and page_number("  auto ", label) is None and page_number(None, label) is None
    assert page_number(" 2.5 ", label) == 2.5 and page_number("0", label) == 0.0  # 0 is a value, refused downstream
    for text in ("abc", "1e309", "nan", "-inf"):
        with pytest.raises(InputError, match=label):
            page_number(text, label)
    with pytest.raises(InputError, match="three finite numbers"):
        parse_anchor("10 20 1e309")


def test_recon_mesh_options_in_a_message_are_named_as_the_page_names_them():
    from recon.app.job import PAGE_LABELS, in_page_words

    worded = in_page_words("argument --depth-scale: must be positive, got '0'")
    assert worded == f"{PAGE_LABELS['--depth-scale']!r}: must be positive, got '0'"
    assert in_page_words("-k must be >= 0; see --median-depth") == (
        f"{PAGE_LABELS['-k']!r} must be >= 0; see {PAGE_LABELS['--median-depth']!r}"
    )
    assert in_page_words("a depth-scale of --nonsense, file-k.png") == "a depth-scale of --nonsense, file-k.png"


def test_an_upload_two_sessions_share_goes_with_the_last_of_them(tmp_path):
    """Gradio keeps one file per content, so two users who upload the same photo hold one path."""
    sessions = Sessions(tmp_path / "cache")
    shared = tmp_path / "cache" / "3f2a" / "photo.jpg"
    shared.parent.mkdir(parents=True)
    shared.write_bytes(b"jpeg")
    sessions.new_run("first", [str(shared)])
    sessions.new_run("second", [str(shared)])
    sessions.close("first")
    assert shared.exists()  # the second session's run still reads it
    sessions.close("second")
    assert not shared.exists() and not shared.parent.exists()


def test_every_declared_option_is_a_page_field_whose_value_reaches_the_configuration():
    """An option declared once (recon.core.config.option) appears on the page and reaches the library."""
    import gradio as gr

    from recon.app.job import DECLARED
    from recon.app.page import NOT_SHOWN, declared_field, request_of

    empty = dict.fromkeys(("photo", "depth", "normal", "mask", "depth_scale", "camera_value"))
    empty |= {"median_depth": None, "prior_weight": None, "anchor": "", "normal_convention": "geowizard"}
    empty |= {"camera": "EXIF, else estimated", "fusion": "auto", "decimate": 1.0, "watertight": False}
    assert set(DECLARED) - set(NOT_SHOWN), "the page shows the declared options"
    for name, declared in DECLARED.items():
        if name in NOT_SHOWN:
            continue
        spec = declared.metadata["option"]
        with gr.Blocks():
            widget = declared_field(name)
        assert widget.label == spec["label"] and widget.elem_id == name.replace("_", "-")
        if "choices" in spec:
            given = expected = next(choice for choice in spec["choices"] if choice != declared.default)
        elif spec.get("action") == "store_true":
            given = expected = not declared.default
        else:  # a text field, read by the declared type
            given, expected = f" {declared.default * 2} ", spec["type"](str(declared.default * 2))
        config = request_of({**empty, name: given}).config()
        assert getattr(config, name) == expected != declared.default, name
        if "type" in spec:
            assert getattr(request_of({**empty, name: ""}).config(), name) == declared.default
            with pytest.raises(InputError, match=f"'{spec['label']}'"):
                request_of({**empty, name: "-1"}).config()
