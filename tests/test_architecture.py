"""The code's shape, checked: one-way layers (import-linter's contracts in pyproject.toml), one
door for the CLI, no torch in commands that never train, and one source for shared facts."""

from __future__ import annotations

import ast
import dataclasses
import subprocess
import sys
import textwrap
import typing
from pathlib import Path

from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")
FIRST_PARTY = ("transfer", "domains", "adapters", "cli")
# Where a first-party import may sit inside a function, and why: the api imports torch-side
# modules only in the commands that train; domains load a simulator only when one is made.
LAZY_FIRST_PARTY = {
    "transfer/api.py",
    "domains/registry.py",
    "domains/pybullet_houses/__init__.py",
    "domains/sapien_scenes/__init__.py",
}


def _sources() -> list[Path]:
    return sorted(
        [
            *(ROOT / "transfer").rglob("*.py"),
            *(ROOT / "domains").rglob("*.py"),
            *(ROOT / "adapters").rglob("*.py"),
            ROOT / "cli.py",
        ]
    )


def _imported(node: ast.Import | ast.ImportFrom) -> list[str]:
    if isinstance(node, ast.ImportFrom):
        return [node.module or ""]
    return [a.name for a in node.names]


def test_the_import_contracts_hold() -> None:
    proc = subprocess.run([str(LINT_IMPORTS)], cwd=ROOT, capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:]
    assert "0 broken" in proc.stdout


def test_the_layer_contract_catches_an_upward_import(tmp_path: Path) -> None:
    """The same contract type on a two-module package whose lower layer imports the upper one."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "high.py").write_text("X = 1\n")
    (pkg / "low.py").write_text(
        "def f():\n    from pkg import high  # inside a function: still an arrow\n    return high.X\n"
    )
    (tmp_path / ".importlinter").write_text(
        textwrap.dedent("""\
        [importlinter]
        root_package = pkg
        [importlinter:contract:layers]
        name = layers
        type = layers
        containers =
            pkg
        layers =
            high
            low
        """)
    )
    proc = subprocess.run(
        [str(LINT_IMPORTS)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=False,
        env={"PYTHONPATH": str(tmp_path)},
    )
    assert proc.returncode == 1, proc.stdout
    assert "pkg.low -> pkg.high" in proc.stdout


def test_the_cli_imports_one_module_of_ours() -> None:
    tree = ast.parse((ROOT / "cli.py").read_text())
    ours = {
        m
        for n in ast.walk(tree)
        if isinstance(n, ast.Import | ast.ImportFrom)
        for m in _imported(n)
        if m.split(".")[0] in FIRST_PARTY
    }
    assert ours == {"transfer"}  # `from transfer import api`
    names = {
        a.name
        for n in ast.walk(tree)
        if isinstance(n, ast.ImportFrom) and n.module == "transfer"
        for a in n.names
    }
    assert names == {"api"}


def test_no_module_forwards_names_or_hides_first_party_imports_in_functions() -> None:
    lazy = []
    for path in _sources():
        tree = ast.parse(path.read_text())
        rel = path.relative_to(ROOT).as_posix()
        assert not any(isinstance(n, ast.FunctionDef) and n.name == "__getattr__" for n in tree.body), (
            f"{rel} forwards names with __getattr__"
        )
        for fn in (n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)):
            for node in (n for n in ast.walk(fn) if isinstance(n, ast.Import | ast.ImportFrom)):
                if (
                    any(m.split(".")[0] in FIRST_PARTY for m in _imported(node))
                    and rel not in LAZY_FIRST_PARTY
                ):
                    lazy.append(f"{rel}:{node.lineno} ({fn.name})")
    assert not lazy, f"first-party imports inside functions: {lazy}"


# The learner: every module of transfer/learn/ (the policy, its encoders, PPO and its terms, the teachers).
LEARNER = tuple(
    ".".join(f.relative_to(ROOT).with_suffix("").parts)
    for f in sorted((ROOT / "transfer" / "learn").rglob("*.py"))
    if f.stem != "__init__"
)


def _module_file(module: str) -> Path | None:
    base = ROOT.joinpath(*module.split("."))
    return next((f for f in (base.with_suffix(".py"), base / "__init__.py") if f.exists()), None)


def _reaches(module: str, seen: set[str]) -> set[str]:
    """Every first-party module `module` imports, directly or through others (an AST walk, no import)."""
    path = _module_file(module)
    if path is None or module in seen:
        return seen
    seen.add(module)
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import | ast.ImportFrom):
            for name in _imported(node):
                if name.split(".")[0] in FIRST_PARTY:
                    _reaches(name, seen)
                    # `from transfer.learn.ppo import distributed`: a submodule
                    if isinstance(node, ast.ImportFrom):
                        for alias in node.names:
                            _reaches(f"{name}.{alias.name}", seen)
    return seen


def test_the_learner_imports_nothing_from_report_or_runs() -> None:
    """The learner (PPO and its terms, the policy, backbones, teachers) writes metrics by name and
    never reads the table code, the storage code or a job, directly or through another module."""
    assert (
        "transfer.learn.ppo.trainer" in LEARNER
        and "transfer.learn.ppo.terms" in LEARNER
        and "transfer.learn.policy" in LEARNER
    )
    for module in LEARNER:
        bad = sorted(
            m
            for m in _reaches(module, set())
            if m.startswith(("transfer.report", "transfer.runs", "transfer.jobs"))
        )
        assert not bad, f"{module} reaches {bad}"
    # the walk does find such imports
    assert any(m.startswith("transfer.runs") for m in _reaches("transfer.jobs.training", set()))


def test_commands_that_never_train_import_no_torch(tmp_path: Path) -> None:
    """Each command in a fresh interpreter: `runs`, `shipped`, `eval --agent`, `house`, `export`, `plot`, `pack` and `unpack` (on a
    registry without their sweep: the same modules load before the one-line refusal)."""
    script = textwrap.dedent(f"""\
        import sys
        from typer.testing import CliRunner
        from cli import app
        db = {str(tmp_path / "runs.db")!r}
        for args in (["runs", "--db", db], ["shipped"], ["eval", "--agent", "random", "--episodes", "1", "--resolution", "16", "--json"],
                     ["house", "--out", {str(tmp_path / "h.json")!r}], ["export", "--sweep", "s-none", "--db", db],
                     ["plot", "--sweep", "s-none", "--db", db, "--out", {str(tmp_path / "plots")!r}],
                     ["pack", "--run", "r-none", "--out", {str(tmp_path / "pack")!r}, "--db", db], ["unpack", {str(tmp_path / "pack")!r}, "--db", db]):
            result = CliRunner().invoke(app, args)
            assert result.exit_code in (0, 2), (args, result.output, result.exception)
            assert "torch" not in sys.modules, args
        print("ok")
        """)
    proc = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert proc.stdout.strip() == "ok", proc.stderr[-3000:]


def test_the_models_reward_and_semantic_domains_have_one_source() -> None:
    from domains import reward, task
    from transfer import config

    assert typing.get_args(config.Bottleneck) == config.BOTTLENECKS
    assert config.RewardConfig().model_dump() == dataclasses.asdict(reward.Reward())
    assert config.RewardConfig().to_reward() == task.DomainSpec.__dataclass_fields__["reward"].default
    assert task.SEMANTIC_DOMAINS is reward.SEMANTIC_DOMAINS is config.schema.SEMANTIC_DOMAINS
    assert [config.paper_name(b) for b in config.BOTTLENECKS][:2] == ["EmbCLIP", "EmbCLIP-Codebook"]
    help_text = (
        CliRunner().invoke(__import__("cli").app, ["pretrain", "--help"], env={"COLUMNS": "400"}).output
    )
    for name, (_, paper) in config.MODELS.items():
        assert name in help_text and paper in help_text


def test_no_function_of_the_library_takes_more_than_ten_parameters() -> None:
    """A function past ten parameters wants a typed request or settings object (issue 38's rule);
    `self` and `cls` do not count, and cli.py's typer commands are exempt (each option is one)."""
    over = []
    for package in ("transfer", "domains", "adapters"):
        for path in sorted((ROOT / package).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    a = node.args
                    names = [x.arg for x in (*a.posonlyargs, *a.args, *a.kwonlyargs)]
                    count = len(names) + bool(a.vararg) + bool(a.kwarg) - (names[:1] in (["self"], ["cls"]))
                    if count > 10:
                        over.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({count})")
    assert not over, over
