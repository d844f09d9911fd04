"""Install footprint of mav-ahrs: what each extra brings, in MB on disk (issue #13, a light install).

Two parts, both printed as tables for docs/performance.md:

* ``--build DIR``: builds the wheel once and a fresh venv per install set in DIR (core, the user's
  ``[live,mqtt,replay]``, ``[all]``, the demo's ``[live]``, everything), from the registries pip is
  configured with, and prints ``du`` of each venv (an empty venv, pip and setuptools included, is
  printed too, as the baseline).
* always: in the venv with every extra (``--venv``, default the biggest one built, else ``.venv``),
  each extra's own distributions (beyond core) and their size, from the installed files (``.pyc``
  included) that each distribution's RECORD lists.

    .venv/bin/python scripts/bench_install.py --build /tmp/mav-ahrs-sizes     # a few minutes
    .venv/bin/python scripts/bench_install.py --venv .venv                    # the extras table only
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

SETS = {
    "empty venv": None,
    "core": "",
    "live (scripts/demo)": "live",
    "live,mqtt,replay": "live,mqtt,replay",
    "all": "all",
    "all,parquet,fast,dask": "all,parquet,fast,dask",
}

# Run inside the measured venv: per distribution its size and requirements (markers evaluated), and
# the extras of mav-ahrs with their requirement names.
_PROBE = r"""
import json, os, re, sys
from importlib import metadata
from pip._vendor.packaging.requirements import Requirement

def norm(name):
    return re.sub(r"[-_.]+", "-", name).lower()

dists = {}
for d in metadata.distributions():
    size = 0
    for f in d.files or ():
        p = d.locate_file(f)
        try:
            size += os.path.getsize(p)
        except OSError:
            pass
    reqs = []
    for text in d.requires or ():
        r = Requirement(text)
        if r.marker is None or r.marker.evaluate({"extra": ""}):
            reqs.append([norm(r.name), sorted(r.extras)])
    extras = {}
    for text in d.requires or ():
        r = Requirement(text)
        for extra in d.metadata.get_all("Provides-Extra") or ():
            m = r.marker
            if m is not None and m.evaluate({"extra": extra}) and not m.evaluate({"extra": ""}):
                extras.setdefault(extra, []).append([norm(r.name), sorted(r.extras)])
    dists[norm(d.metadata["Name"])] = {"size": size, "requires": reqs, "extras": extras}
print(json.dumps(dists))
"""


def probe(python: Path) -> dict[str, dict[str, object]]:
    out = subprocess.run([str(python), "-c", _PROBE], capture_output=True, text=True, check=True)
    data: dict[str, dict[str, object]] = json.loads(out.stdout)
    return data


def closure(dists: dict[str, dict[str, object]], roots: list[tuple[str, list[str]]]) -> set[str]:
    """Every installed distribution that ``roots`` (name, extras) pull in."""
    seen: set[str] = set()
    todo = list(roots)
    while todo:
        name, extras = todo.pop()
        info = dists.get(name)
        key = f"{name}[{','.join(extras)}]"
        if info is None or key in seen:
            continue
        seen.add(key)
        seen.add(name)
        todo.extend((n, e) for n, e in info["requires"])  # type: ignore[attr-defined]
        for extra in extras:
            todo.extend((n, e) for n, e in info["extras"].get(extra, []))  # type: ignore[attr-defined]
    return {s for s in seen if "[" not in s}


def mb(n: float) -> str:
    return f"{n / 1e6:.0f}"


def du_mb(path: Path) -> int:
    out = subprocess.run(["du", "-sm", str(path)], capture_output=True, text=True, check=True)
    return int(out.stdout.split()[0])


def build(dest: Path) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    wheels = dest / "wheel"
    wheels.mkdir(exist_ok=True)
    for old in wheels.glob("*.whl"):
        old.unlink()
    pip_q = ["-m", "pip", "--quiet"]
    subprocess.run(
        [sys.executable, *pip_q, "wheel", "--no-deps", "-w", str(wheels), str(ROOT)],
        check=True,
        capture_output=True,
    )
    (wheel,) = wheels.glob("mav_ahrs-*.whl")
    biggest = dest / "v_all_parquet_fast_dask"
    print(f"{'install':<24} {'venv MB (du -sm)':>16}")
    for label, extras in SETS.items():
        venv = dest / ("v_" + (label.split()[0].replace(",", "_") if extras is not None else "empty"))
        subprocess.run([sys.executable, "-m", "venv", "--clear", str(venv)], check=True)
        py = venv / "bin" / "python"
        if extras is not None:
            req = str(wheel) if not extras else f"mav-ahrs[{extras}] @ {wheel.as_uri()}"
            out = subprocess.run(
                [str(py), *pip_q, "install", req], env=_quiet_env(), capture_output=True, text=True
            )
            if out.returncode != 0:
                raise SystemExit(f"pip install {req} failed:\n{out.stdout}{out.stderr}")
        print(f"{label:<24} {du_mb(venv):>16}", flush=True)
    return biggest


def _quiet_env() -> dict[str, str]:
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)  # pip compiles the .pyc files, as on a user's machine
    return env


def extras_table(python: Path) -> None:
    dists = probe(python)
    me = dists["mav-ahrs"]
    core = closure(dists, [("mav-ahrs", [])])
    size = {name: int(info["size"]) for name, info in dists.items()}  # type: ignore[call-overload]
    print(f"core (numpy, pymavlink and theirs): {mb(sum(size[n] for n in core))} MB of site-packages")
    for name in sorted(core - {"mav-ahrs"}, key=lambda n: -size[n]):
        print(f"    {name:<28} {mb(size[name]):>5} MB")
    print(f"{'extra':<10} {'MB beyond core':>14}  brings")
    for extra in sorted(me["extras"]):  # type: ignore[call-overload]
        own = closure(dists, [("mav-ahrs", [extra])]) - core
        missing = [n for n, _e in me["extras"][extra] if n not in dists]  # type: ignore[index]
        names = ", ".join(sorted(own, key=lambda n: -size[n])[:8]) + (", ..." if len(own) > 8 else "")
        note = f"  (not installed here: {', '.join(missing)})" if missing else ""
        print(f"{extra:<10} {mb(sum(size[n] for n in own)):>14}  {names}{note}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--build", metavar="DIR", help="build a venv per install set in DIR and print du")
    p.add_argument("--venv", help="the venv to read the extras' sizes from (default .venv or the built one)")
    args = p.parse_args(argv)
    venv = Path(args.venv) if args.venv else ROOT / ".venv"
    if args.build:
        built = build(Path(args.build))
        if not args.venv:
            venv = built
    extras_table(venv / "bin" / "python")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
