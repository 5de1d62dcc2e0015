"""Regenerate ``mavroute/link/dialect.py`` from ``mavroute/link/mavroute.xml`` with mavgen.

Run from the repository root::

    .venv/bin/python tools/gen_dialect.py            # rewrite the committed module
    .venv/bin/python tools/gen_dialect.py --check    # exit 1 if the committed module is stale

mavgen resolves ``<include>standard.xml</include>`` relative to our XML, so the generation
copies pymavlink's shipped ``standard.xml`` and ``minimal.xml`` next to a copy of our XML in a
temporary directory. Those copies are never written into the repository.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import os
import shutil
import sys
import tempfile
from pathlib import Path
from types import ModuleType

REPO_ROOT = Path(__file__).resolve().parent.parent
XML_PATH = REPO_ROOT / "mavroute" / "link" / "mavroute.xml"
MODULE_PATH = REPO_ROOT / "mavroute" / "link" / "dialect.py"

#: pymavlink's own message definitions that our XML includes (directly or through standard.xml).
INCLUDED_XMLS = ("standard.xml", "minimal.xml")


def pymavlink_definitions_dir() -> Path:
    """Return the directory of pymavlink's shipped MAVLink 2 XML definitions.

    Returns
    -------
    Path
        ``<site-packages>/pymavlink/dialects/v20``.
    """
    import pymavlink.dialects.v20 as v20

    return Path(v20.__file__).resolve().parent


def generate(xml_path: Path, out_path: Path) -> None:
    """Generate a Python 3, wire protocol 2.0 pymavlink module from a dialect XML.

    Parameters
    ----------
    xml_path : Path
        The dialect XML (it includes ``standard.xml``).
    out_path : Path
        Where to write the generated module. Its parent directory must exist.

    Raises
    ------
    RuntimeError
        If mavgen rejects the XML (validation or parse error); the message carries
        mavgen's own output.
    """
    from pymavlink.generator import mavgen, mavparse

    with tempfile.TemporaryDirectory(prefix="mavroute-gen-") as tmp:
        tmp_dir = Path(tmp)
        for name in INCLUDED_XMLS:
            shutil.copyfile(pymavlink_definitions_dir() / name, tmp_dir / name)
        # The module's DIALECT constant is the output file's base name: keep it "mavroute".
        shutil.copyfile(xml_path, tmp_dir / "mavroute.xml")
        generated = tmp_dir / "mavroute.py"
        opts = mavgen.Opts(
            str(generated), wire_protocol=mavparse.PROTOCOL_2_0, language="Python3", validate=True
        )
        log = io.StringIO()
        try:
            with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
                ok = mavgen.mavgen(opts, [str(tmp_dir / "mavroute.xml")])
        except SystemExit as exc:  # mavgen exits on some validation errors
            raise RuntimeError(f"mavgen failed on {xml_path}: {log.getvalue()}") from exc
        if not ok or not generated.exists():
            raise RuntimeError(f"mavgen failed on {xml_path}: {log.getvalue()}")
        shutil.copyfile(generated, out_path)


def load_module(path: Path, name: str) -> ModuleType:
    """Import a generated module from ``path`` as a private module (not in ``sys.modules``).

    Tests use it to load an independently generated copy beside the committed one.

    Parameters
    ----------
    path : Path
        The generated ``.py`` file.
    name : str
        The module's ``__name__``.

    Returns
    -------
    module
    """
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot import {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the process exit code."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--xml", type=Path, default=XML_PATH, help="dialect XML (default: %(default)s)")
    parser.add_argument("--out", type=Path, default=MODULE_PATH, help="module to write (default: %(default)s)")
    parser.add_argument("--check", action="store_true", help="only check that --out is up to date")
    args = parser.parse_args(argv)
    if not args.check:
        generate(args.xml, args.out)
        print(f"wrote {os.path.relpath(args.out)}")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        fresh = Path(tmp) / "dialect.py"
        generate(args.xml, fresh)
        if fresh.read_bytes() != args.out.read_bytes():
            print(f"{args.out} is stale: run tools/gen_dialect.py", file=sys.stderr)
            return 1
    print(f"{os.path.relpath(args.out)} is up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
