"""The project stands alone and keeps its facts in one place."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

from fracjoint.codegen import generate as gen
from fracjoint.derive.errors import require
from fracjoint.sim.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _tracked() -> list[Path]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:
        pytest.skip("not a git checkout")
    return [ROOT / name for name in out.stdout.splitlines()]


def test_no_file_cites_the_internal_brief():
    words = re.compile("DESIGN" + r"\.md|shared" + "/")
    offenders = [str(p.relative_to(ROOT)) for p in _tracked()
                 if p.suffix not in (".png",) and p.is_file()
                 and words.search(p.read_text(errors="ignore"))]
    assert offenders == []
    design = ROOT / "docs" / "design.md"
    assert design.is_file() and "docs/design.md" in (ROOT / "README.md").read_text()


def test_vector_offsets_live_in_the_layout_module():
    pattern = re.compile(r"1[19] \* n|8 \* n")
    offenders = [str(p.relative_to(ROOT)) for p in _tracked()
                 if p.suffix in (".py", ".c", ".h") and "generated" not in p.parts
                 and p.name != "layout.py" and pattern.search(p.read_text())]
    assert offenders == []


def test_generate_refuses_to_write_into_an_installed_package(tmp_path, monkeypatch, capsys):
    installed = tmp_path / "site-packages" / "fracjoint" / "generated"
    installed.mkdir(parents=True)
    (installed / "marker").write_text("untouched")
    monkeypatch.setattr(gen, "default_generated_dir", lambda: installed)
    assert main(["generate"]) == 2
    assert "--out" in capsys.readouterr().err
    assert [p.name for p in installed.iterdir()] == ["marker"]
    assert main(["generate", "--out", str(tmp_path / "mine")]) == 0
    assert (tmp_path / "mine" / "fj_model.c").is_file()


def test_the_checkout_is_recognised():
    assert gen.is_source_checkout(ROOT / "generated")


@pytest.mark.slow
def test_a_plain_install_keeps_its_package_intact(tmp_path):
    """A non-editable install (copied into a folder), then `fracjoint generate` elsewhere."""
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                    "--no-build-isolation", "--target", str(target), str(ROOT)], check=True)
    package = target / "fracjoint" / "generated"
    before = {p.name: p.read_bytes() for p in package.iterdir() if p.is_file()}
    work = tmp_path / "empty"
    work.mkdir()
    code = "import sys; from fracjoint.sim.cli import main; sys.exit(main(['generate']))"
    run = subprocess.run([sys.executable, "-c", code], cwd=work, capture_output=True, text=True,
                         env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"})
    assert run.returncode == 2, run.stderr
    assert "--out" in run.stderr and str(target) in run.stderr and "Traceback" not in run.stderr
    assert {p.name: p.read_bytes() for p in package.iterdir() if p.is_file()} == before
    assert list(work.iterdir()) == []


def test_a_missing_extra_names_its_install_command():
    from fracjoint.derive.errors import EnvironmentFailure

    with pytest.raises(EnvironmentFailure, match=r"pip install 'fracjoint\[demo\]'"):
        require("fracjoint_no_such_module", "demo")


def test_the_readme_is_short_and_the_manual_lists_every_page():
    """The README stays an entry (≤ 250 lines); every page of docs/ is in the site's nav and
    linked from the README, so none is orphaned."""
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 250
    nav = (ROOT / "mkdocs.yml").read_text()
    for page in sorted((ROOT / "docs").glob("*.md")):
        assert f" {page.name}" in nav, page.name
        assert page.name == "index.md" or f"docs/{page.name}" in readme, page.name
