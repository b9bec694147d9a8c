"""The serving path and the offline jobs must not need torch: importing their components loads no torch."""
import subprocess
import sys

MODULES = ["runtime", "postprocess", "service", "datasets", "datasets.sim", "evaluation", "cli.main", "jobs"]


def test_torch_free_components_do_not_import_torch():
    import importlib
    import pkgutil

    names = []
    for comp in MODULES:
        names.append(f"superfusion.{comp}")
        pkg = importlib.import_module(f"superfusion.{comp}")
        if hasattr(pkg, "__path__"):  # a package: every module in it
            names += [f"superfusion.{comp}.{m.name}" for m in pkgutil.iter_modules(pkg.__path__)]
    code = (
        "import importlib, sys\n"
        f"names = {names!r}\n"
        "for n in names:\n"
        "    try:\n"
        "        importlib.import_module(n)\n"
        "    except ImportError as e:\n"
        "        if 'fastapi' in str(e) or 'uvicorn' in str(e):\n"
        "            continue\n"
        "        raise\n"
        "from superfusion.cli.main import build_parser\n"
        "build_parser()  # every command's module and flags\n"
        "bad = [m for m in sys.modules if m == 'torch' or m.startswith('torch.')]\n"
        "print('TORCH' if bad else 'CLEAN')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("CLEAN"), f"torch imported by one of {names}"
