"""The package as a user installs it: a wheel that carries its agents and textures, and that
plays from a folder outside the clone; Gymnasium registration in any import order.

The wheel is built once per session (``pip wheel --no-deps --no-build-isolation``: the build
backend, hatchling, is in the test extra, so nothing is downloaded) and installed with
``pip install --no-deps --target DIR``. The installed copy runs with ``python -S`` and
``PYTHONPATH=DIR:<this venv's site-packages>``: DIR is the only place ``jenga_viz`` can come
from (``-S`` skips the ``.pth`` line that points an editable install at the checkout), and
the dependencies come from the venv.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(300)

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "pybullet", "viser", "pettingzoo")


def _pip(*args: str, cwd: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "pip", *args], capture_output=True, text=True, cwd=cwd, timeout=240)
    assert done.returncode == 0, f"pip {' '.join(args)} failed:\n{done.stdout}\n{done.stderr}"


@pytest.fixture(scope="session")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    _pip("wheel", "--no-deps", "--no-build-isolation", "--quiet", "--wheel-dir", str(out), str(REPO), cwd=out)
    (built,) = out.glob("jenga_viz-*.whl")
    return built


@pytest.fixture(scope="session")
def installed(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel installed into a folder of its own (no dependencies: those are the venv's)."""
    target = tmp_path_factory.mktemp("target")
    _pip("install", "--no-deps", "--quiet", "--target", str(target), str(wheel), cwd=target)
    return target


def run_installed(target: Path, args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """``args`` run by this interpreter with only ``target`` (and the venv's dependencies) on the path."""
    paths = dict.fromkeys([str(target), sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]])
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "JENGA_VIZ_CHECKPOINTS")}
    env["PYTHONPATH"] = os.pathsep.join(paths)
    return subprocess.run([sys.executable, "-S", *args], capture_output=True, text=True, cwd=cwd, env=env,
                          timeout=240)


def shipped_files(folder: str, pattern: str = "*") -> list[Path]:
    found = [p for p in (REPO / folder).rglob(pattern)
             if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"]
    assert found, f"nothing in {folder}/ matches {pattern}"
    return sorted(found)


# --- the wheel -------------------------------------------------------------------------------

def test_the_wheel_carries_every_checkpoint_and_static_file(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        expected = shipped_files("checkpoints", "*.safetensors") + shipped_files("static")
        for path in expected:
            inside = "jenga_viz/" + path.relative_to(REPO).as_posix()
            assert inside in names, f"the wheel lacks {inside}"
            assert z.read(inside) == path.read_bytes(), f"{inside} in the wheel differs from {path}"
    assert len(shipped_files("checkpoints", "*.safetensors")) >= 19  # 16 solo heights, 2 pybullet, versus
    assert "jenga_viz/resources.py" in names and "jenga_viz/py.typed" in names
    assert not [n for n in names if n.startswith(("tests/", "docs/", "scripts/", "checkpoints/", "static/"))]


def test_the_installed_wheel_plays_from_a_folder_outside_the_clone(installed: Path, tmp_path: Path) -> None:
    done = run_installed(installed, [str(installed / "bin" / "jenga-viz"), "eval", "--levels", "5", "--episodes", "1",
                                     "--json"], cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert (result["mean_moves"], result["optimum"], result["collapse_rate"]) == (20.0, 20, 0.0)
    # The agent came from the installed package, not from the clone.
    assert Path(result["checkpoint"]) == installed / "jenga_viz" / "checkpoints" / "dqn-levels-05.safetensors"


def test_the_installed_wheel_finds_its_textures_and_agents(installed: Path, tmp_path: Path) -> None:
    code = ("import jenga_viz; from jenga_viz.app.scene import STATIC_DIR; from jenga_viz.agent.api import "
            "default_checkpoint\nprint(jenga_viz.__file__); print(STATIC_DIR / 'table_wood.png'); "
            "print(default_checkpoint(10, physics='pybullet')); print(default_checkpoint(kind='versus'))")
    done = run_installed(installed, ["-c", code], cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    package = installed / "jenga_viz"
    assert [Path(line) for line in done.stdout.split()] == [
        package / "__init__.py", package / "static" / "table_wood.png",
        package / "checkpoints" / "dqn-pybullet-levels-10.safetensors", package / "checkpoints" / "versus.safetensors"]
    assert all(Path(line).is_file() for line in done.stdout.split())


def test_a_missing_or_damaged_packaged_checkpoint_is_one_line_naming_the_file(installed: Path,
                                                                              tmp_path: Path) -> None:
    from jenga_viz.agent.checkpoint import CheckpointError, load_checkpoint

    copy = tmp_path / "target"
    shutil.copytree(installed, copy)
    shipped = copy / "jenga_viz" / "checkpoints" / "dqn-levels-05.safetensors"
    good = shipped.read_bytes()
    command = [str(copy / "bin" / "jenga-viz"), "eval", "--levels", "5", "--episodes", "1", "--json"]

    shipped.unlink()
    done = run_installed(copy, command, cwd=tmp_path)
    assert (done.returncode, done.stdout) == (2, "")
    assert done.stderr == f"jenga-viz eval: error: checkpoint {shipped} does not exist\n"

    shipped.write_bytes(good[:1000])  # truncated, as by a copy cut short
    with pytest.raises(CheckpointError) as refused:  # what the checkout's code says of the same file
        load_checkpoint(shipped)
    done = run_installed(copy, command, cwd=tmp_path)
    assert (done.returncode, done.stdout) == (2, "")
    assert done.stderr == f"jenga-viz eval: error: {refused.value}\n"
    assert str(shipped) in done.stderr and "truncated" in done.stderr


def test_jenga_viz_checkpoints_still_overrides_the_packaged_folder(installed: Path, tmp_path: Path) -> None:
    code = "from jenga_viz.agent.api import default_checkpoint; print(default_checkpoint(7))"
    paths = os.pathsep.join(dict.fromkeys([str(installed), sysconfig.get_paths()["purelib"]]))
    env = {**os.environ, "PYTHONPATH": paths, "JENGA_VIZ_CHECKPOINTS": str(tmp_path)}
    done = subprocess.run([sys.executable, "-S", "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert Path(done.stdout.strip()) == tmp_path / "dqn-levels-07.safetensors"


def test_the_checkout_finds_its_own_folders() -> None:
    """A source tree or editable install has no folders in the package: the top-level ones serve."""
    from jenga_viz.resources import shipped_dir

    assert not (REPO / "jenga_viz" / "checkpoints").exists()
    assert shipped_dir("checkpoints") == REPO / "checkpoints"
    assert shipped_dir("static") == REPO / "static"
    with pytest.raises(ValueError, match="no shipped folder 'docs'"):
        shipped_dir("docs")


# --- Gymnasium, in any import order ------------------------------------------------------------

MAKE = ("env = gymnasium.make('jenga_viz/Jenga-v0', levels=18, observation='direction')\n"
        "obs, info = env.reset(seed=0, options={'layout': '001 111 011 010 101'})\n"
        "print('made', obs.shape, int(info['action_mask'].sum()))")


@pytest.mark.parametrize("imports", [
    ["import jenga_viz", "import gymnasium"],
    ["import gymnasium", "import jenga_viz"],
    ["import jenga_viz", "from gymnasium import spaces", "import gymnasium"],  # a submodule first
    ["import jenga_viz", "import pettingzoo", "import gymnasium"],              # gymnasium through another package
    ["import jenga_viz.envs", "import gymnasium"],
])
def test_gymnasium_makes_the_environment_in_any_import_order(imports: list[str], tmp_path: Path) -> None:
    first, rest = imports[0], imports[1:]
    code = (f"import sys\n{first}\n"
            f"print('loaded', *[m for m in {HEAVY + ('gymnasium',)!r} if m in sys.modules])\n"
            + "\n".join(rest) + "\n" + MAKE)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert done.returncode == 0, done.stderr
    loaded, made = done.stdout.splitlines()
    if first == "import jenga_viz":  # the rules only: none of the heavy libraries, nor gymnasium
        assert loaded == "loaded", f"`import jenga_viz` loaded {loaded.split()[1:]}"
    assert made == "made (2, 52, 3) 5"  # 5 legal moves in the seed's Figure 1


def test_the_import_check_sees_a_heavy_module(tmp_path: Path) -> None:
    """Guards the test above: its report does name what an import loaded."""
    code = f"import sys\nimport jenga_viz.agent.api\nprint(*[m for m in {HEAVY!r} if m in sys.modules])"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "torch" in done.stdout.split()


# --- the front door: the README and the pages it links -------------------------------------------

README = REPO / "README.md"
DEMO = REPO / "docs" / "demo.gif"


def test_the_readme_is_short_and_shows_the_agent_playing() -> None:
    import re

    from PIL import Image

    text = README.read_text()
    assert len(text.splitlines()) <= 200, f"README.md has {len(text.splitlines())} lines"
    assert "](docs/demo.gif)" in text, "the README does not show the animated demo"
    assert DEMO.stat().st_size <= 3_000_000, f"docs/demo.gif is {DEMO.stat().st_size / 1e6:.1f} MB"
    with Image.open(DEMO) as gif:
        assert gif.format == "GIF" and gif.n_frames >= 10, "docs/demo.gif is not an animation"
        played = 0
        for i in range(gif.n_frames):
            gif.seek(i)
            played += gif.info.get("duration", 0)
    assert played >= 5000, f"docs/demo.gif plays for {played} ms"
    for command in ("make serve", "make test", "make test-slow", "make demo"):  # the two commands, the slow checks
        assert re.search(rf"(?<![\w-]){re.escape(command)}(?![\w-])", text), f"the README does not show {command}"


@pytest.mark.parametrize("page", ["README.md", "docs/results.md", "docs/install.md", "docs/rules.md"])
def test_the_front_pages_name_no_issue_numbers(page: str) -> None:
    import re

    text = (REPO / page).read_text()
    assert not re.findall(r"\bissues? #?\d+|\(issue", text, re.IGNORECASE)


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    import re

    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_every_link_of_the_readme_and_docs_leads_somewhere() -> None:
    import re

    pages = [README, *sorted((REPO / "docs").glob("*.md"))]
    broken = []
    for page in pages:
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            if target.startswith(("http://", "https://", "mailto:")):
                continue
            path, _, anchor = target.partition("#")
            linked = page.parent / path if path else page
            if not linked.exists():
                broken.append(f"{page.name}: {target} (no such file)")
            elif anchor and linked.suffix == ".md" and anchor not in {
                    _slug(h) for h in re.findall(r"^#+ (.*)$", linked.read_text(), re.MULTILINE)}:
                broken.append(f"{page.name}: {target} (no such heading)")
    assert not broken, "\n".join(broken)


def test_make_demo_rewrites_the_readme_s_picture() -> None:
    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    done = subprocess.run(["make", "-n", "demo"], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "scripts/demo.py --out docs/demo.gif" in done.stdout


@pytest.mark.slow
@pytest.mark.browser
@pytest.mark.timeout(600)
def test_the_demo_script_records_a_real_game(tmp_path: Path) -> None:
    """scripts/demo.py against a real server and chromium: one agent move, as an animated GIF."""
    from PIL import Image

    if not os.path.exists("/usr/bin/chromium"):
        pytest.skip("Debian chromium is not installed at /usr/bin/chromium (make test installs it as root)")
    out = tmp_path / "demo.gif"
    done = subprocess.run([sys.executable, str(REPO / "scripts" / "demo.py"), "--out", str(out), "--moves", "1"],
                          capture_output=True, text=True, cwd=tmp_path, timeout=540)
    assert done.returncode == 0, done.stdout + done.stderr
    with Image.open(out) as gif:
        assert gif.n_frames >= 3 and out.stat().st_size <= 3_000_000
