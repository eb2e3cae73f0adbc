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
