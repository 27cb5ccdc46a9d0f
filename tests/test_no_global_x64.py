"""No test module switches float64 on at import: a module-level ``jax.config.update("jax_enable_x64",
True)`` runs at collection and turns every later test of the session to float64, which breaks the
float32 PPO and simulator tests (found twice: issue 31, and again when five new modules did it in
wave 4). Such a module says ``pytestmark = pytest.mark.usefixtures("float64")`` (conftest.py)."""

import ast
from pathlib import Path

TESTS = Path(__file__).resolve().parent


def _module_level_x64(path: Path) -> bool:
    for node in ast.parse(path.read_text()).body:  # top-level statements only, not inside functions
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Call):
            call = node.value
            if (getattr(call.func, "attr", "") == "update" and call.args
                    and isinstance(call.args[0], ast.Constant) and call.args[0].value == "jax_enable_x64"):
                return True
    return False


def test_no_test_module_enables_x64_at_import():
    bad = [str(p.relative_to(TESTS)) for p in sorted(TESTS.rglob("*.py")) if _module_level_x64(p)]
    assert not bad, f"module-level jax_enable_x64 in {bad}: use pytestmark = pytest.mark.usefixtures('float64')"
