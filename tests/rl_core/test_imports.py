"""The math modules of rl_core stay import-light (DESIGN.md, convention 7)."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _modules_after(code: str) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", code + "\nimport sys, json; print(json.dumps(sorted(sys.modules)))"],
        cwd=ROOT, capture_output=True, text=True, check=True,
    )
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def test_math_modules_import_no_heavy_dependencies():
    mods = _modules_after("import rl_core.masked, rl_core.advantages, rl_core.kl, rl_core.losses, rl_core.ppo")
    for heavy in ("transformers", "rlhf", "gymnasium"):
        assert heavy not in mods, heavy
    assert not any(m.startswith("rl_core.control") for m in mods)


def test_package_import_is_lazy_and_reexports():
    mods = _modules_after("import rl_core")
    assert "torch" not in mods and "rl_core.ppo" not in mods
    mods = _modules_after("import rl_core; rl_core.gae; rl_core.ppo_update; rl_core.AdaptiveKLController")
    assert {"rl_core.advantages", "rl_core.ppo", "rl_core.kl"} <= mods
    assert "transformers" not in mods and "gymnasium" not in mods


def test_all_exports_resolve():
    import rl_core

    for name in rl_core.__all__:
        assert callable(getattr(rl_core, name)), name
