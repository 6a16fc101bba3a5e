"""The examples in the public docstrings run and print what they show."""

import doctest
import importlib
import pkgutil

import pytest

import geowizard
import recon


def _modules(package) -> list[str]:
    names = [info.name for info in pkgutil.walk_packages(package.__path__, package.__name__ + ".")]
    return [name for name in names if not name.endswith("__main__")]  # a __main__ module runs a tool


MODULES = _modules(recon) + _modules(geowizard)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples in {name} failed (see the output)"


def test_the_public_stages_have_examples():
    """A newcomer can copy a working call from each of these docstrings."""
    documented = {
        "recon.core.camera": ["Intrinsics.from_fov", "Intrinsics.resize", "Intrinsics.to_half_pixel"],
        "recon.core.conventions": ["convert_normals"],
        "recon.core.normals": ["normals_from_depth", "angular_error_deg"],
        "recon.core.checks": ["check_shape"],
    }
    finder = doctest.DocTestFinder()
    for module_name, qualnames in documented.items():
        found = {t.name.removeprefix(f"{module_name}."): t for t in finder.find(importlib.import_module(module_name))}
        for qualname in qualnames:
            assert found.get(qualname) and found[qualname].examples, f"{module_name}.{qualname} has no example"


def test_the_api_reference_documents_every_public_name():
    """docs/api.md has an entry for each exported name, and each has a docstring of its own."""
    from pathlib import Path

    import recon.evaluation

    reference = (Path(__file__).resolve().parents[1] / "docs" / "api.md").read_text()
    for package in (recon, recon.evaluation, geowizard):
        for name in package.__all__:
            if name == "__version__" or name.isupper():  # constants are documented where they are defined
                continue
            value = getattr(package, name)
            assert f"::: {value.__module__}.{name}" in reference or f".{name}\n" in reference, name
            assert (value.__doc__ or "").strip(), f"{package.__name__}.{name} has no docstring"


# --------------------------------------------------------------------------- the commands the pages show

PARSERS = {
    "recon-mesh": "recon.cli.recon_mesh",
    "recon-cues": "recon.cues.cli",
    "recon-eval": "recon.evaluation.cli",
    "recon-app": "recon.app.cli",
    "geowizard": "geowizard.cli",
}
PYTHON_M = {"mesh": "recon-mesh", "cues": "recon-cues", "eval": "recon-eval", "app": "recon-app"}


def shown_commands() -> list[tuple[str, str]]:
    """(page, command line) of every toolkit command in a fenced shell block of the README and the docs pages.

    A line ``a && b`` (or ``;``, ``|``) is two commands; a command with a ``...`` placeholder is left out.
    """
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    commands = []
    for page in [root / "README.md", *sorted((root / "docs").glob("*.md"))]:
        for block in re.findall(r"```(?:bash|sh|console)\n(.*?)```", page.read_text(), re.S):
            for line in block.replace("\\\n", " ").splitlines():
                for part in re.split(r"\s(?:&&|\|\||;|\|)\s", line):
                    command = _toolkit_command(part)
                    if command is not None and "..." not in command:
                        commands.append((page.name, command))
    return commands


def _toolkit_command(text: str) -> str | None:
    """``text`` as a toolkit command (``python -m recon mesh`` as ``recon-mesh``), or None for another command."""
    import shlex

    words = shlex.split(text, comments=True)
    while words and "=" in words[0] and not words[0].startswith("-"):  # VAR=value before a command
        words = words[1:]
    if words[:3] in (["python", "-m", "recon"], ["python3", "-m", "recon"]) and len(words) > 3:
        words = [PYTHON_M.get(words[3], words[3]), *words[4:]]
    return shlex.join(words) if words and words[0] in PARSERS else None


@pytest.mark.parametrize("page, command", shown_commands())
def test_every_command_the_pages_show_parses(page, command, capsys):
    """Each command's options exist and take the values shown (parsed, not run: most need a checkpoint or data)."""
    import shlex

    words = shlex.split(command)
    parser = importlib.import_module(PARSERS[words[0]]).build_parser()
    try:
        parser.parse_args(words[1:])
    except SystemExit as stop:
        assert stop.code == 0, f"{page}: `{command}` does not parse: {capsys.readouterr().err.strip()}"


def _needs_nothing(command: str) -> bool:
    """Whether a shown command runs on what the package brings: the built-in example, a listing, help."""
    words = command.split()
    return "--example" in words or words[1:2] == ["list"] or "--help" in words or "--version" in words


CHEAP_COMMANDS = sorted({command for _, command in shown_commands() if _needs_nothing(command)})


@pytest.mark.slow  # each is an end-to-end run
@pytest.mark.parametrize("command", CHEAP_COMMANDS)
def test_the_cheap_commands_the_pages_show_run(command, tmp_path, monkeypatch, capsys):
    """The commands that need no checkpoint or data are run as shown, and write the files they name."""
    import shlex

    words = shlex.split(command)
    monkeypatch.chdir(tmp_path)
    main = importlib.import_module(PARSERS[words[0]]).main
    try:
        status = main(words[1:])
    except SystemExit as stop:  # --help and --version exit from the parser
        status = stop.code
    assert status == 0, capsys.readouterr().err
    for word in words[1:]:
        if not word.startswith("-") and "." in word:
            assert (tmp_path / word).is_file(), word


def test_some_cheap_command_is_shown():
    assert any("--example" in command for command in CHEAP_COMMANDS)
