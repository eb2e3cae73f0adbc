"""The core library stays UI-free: importing all of xrl_core and running the CLI never loads Streamlit."""

import subprocess
import sys


def test_xrl_core_never_imports_streamlit():
    code = (
        "import pkgutil, importlib, sys, xrl_core\n"
        "for m in pkgutil.walk_packages(xrl_core.__path__, 'xrl_core.'):\n"
        "    importlib.import_module(m.name)\n"
        "from xrl_core.cli.main import build_parser; build_parser()\n"
        "bad = sorted(n for n in sys.modules if n == 'streamlit' or n.startswith('streamlit.'))\n"
        "print(bad); sys.exit(1 if bad else 0)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_the_cli_and_the_dashboards_first_modules_import_no_heavy_dependency():
    """What xrl_core.foundations.lazy lists waits until it is used: `xrl --help` and the modules the dashboard's
    first page imports load none of it (torch and SB3 cost the CLI's start seconds; scipy.stats most of one)."""
    code = (
        "import sys\n"
        "from xrl_core.cli.main import build_parser; build_parser()\n"
        "import dashboard.selection, dashboard.pages, dashboard.context, dashboard.loaders\n"
        "from xrl_core.foundations.lazy import HEAVY\n"
        "heavy = sorted(h for h in HEAVY if any(n == h or n.startswith(h + '.') for n in sys.modules))\n"
        "print(heavy); sys.exit(1 if heavy else 0)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-2000:]


def test_the_dashboard_entry_script_runs_without_the_repository_on_the_path(tmp_path):
    """`streamlit run dashboard/app.py` puts dashboard/ on sys.path, not the repository: the entry script must
    add the root before it imports `dashboard` or `xrl_core` (an import hoisted above it broke every page)."""
    import os
    from pathlib import Path

    app = Path(__file__).resolve().parent.parent / "dashboard" / "app.py"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, str(app)], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                          env=env)
    assert "No module named 'dashboard'" not in proc.stderr and "No module named 'xrl_core'" not in proc.stderr, \
        proc.stderr[-2000:]
