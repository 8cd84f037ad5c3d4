"""Every pose configuration on every protocol of a suite, in one table.

A change to the pose stage is done only when it holds on every scale and kind of motion, beside the
plain baseline on the same frames (DESIGN.md, "No constant tuned on one scene"). This runs the named
pose configurations (``pose.pose_preset``: default, baseline) over a list of protocols, each a map
frame directory and a query frame directory: those of a suite written by ``reloc-synth suite``
(``suite.json``) and any others named on the command line (e.g. the kitchen splits). Each map is
built once and cached (``cli.run.resolve_map``); each (protocol, configuration) run is an ordinary
``reloc-run`` output folder, so an interrupted suite resumes where it stopped.

The table gives, per configuration: full success (5 cm / 5 deg) over all queries, the precision of
the reported poses, the share reported, the median rotation error (a query without pose counts as
infinite, as in ``metrics.evaluate``), full success at 5 cm times the map's scale (the ``scale``
column: the map's median depth over 1.88 m; ``metrics.evaluate``'s ``success_scaled``) and,
where the query folder lists its trusted queries (``trusted.txt``: "timestamp frame-index" lines,
written by the kitchen splits), the full success on those alone.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from ..core.errors import FrameError, InputError, RelocError
from ..core.jsonfile import read_json
from ..core.log import emitter
from ..eval.metrics import covariance_coverage, evaluate
from ..io.frames import open_frames

SUITE_FORMAT = "rgbd-reloc-suite/1"


@dataclass(frozen=True)
class Protocol:
    name: str
    map: Path
    query: Path

    @property
    def trusted(self) -> Path | None:
        p = Path(self.query) / "trusted.txt"
        return p if p.is_file() else None


def read_suite(suite_dir) -> list[Protocol]:
    """The protocols listed in ``suite_dir/suite.json``, their folders relative to it."""
    root = Path(suite_dir)
    path = root / "suite.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (write a suite with reloc-synth suite {root})")
    info = read_json(path, ValueError)
    if info.get("format") != SUITE_FORMAT:
        raise InputError(f"{path}: format is {info.get('format')!r}, expected {SUITE_FORMAT!r}")
    out = []
    for k, p in enumerate(info.get("protocols", [])):
        if not all(isinstance(p.get(f), str) for f in ("name", "map", "query")):
            raise InputError(f"{path}: protocol {k} needs name, map and query")
        out.append(Protocol(p["name"], root / p["map"], root / p["query"]))
    return out


def parse_protocol(spec: str) -> Protocol:
    """``NAME=MAPDIR:QUERYDIR`` as given to ``--protocol``."""
    name, sep, rest = spec.partition("=")
    mapdir, sep2, query = rest.rpartition(":")
    if not sep or not sep2 or not name or not mapdir or not query:
        raise InputError(f"a protocol is NAME=MAPDIR:QUERYDIR, got {spec!r}")
    return Protocol(name, Path(mapdir), Path(query))


def select(protocols: list[Protocol], names) -> list[Protocol]:
    """The protocols named (in that order); all when ``names`` is empty."""
    if not names:
        return list(protocols)
    by = {p.name: p for p in protocols}
    missing = [n for n in names if n not in by]
    if missing:
        raise InputError(f"unknown protocol(s) {', '.join(missing)}; the suite has {', '.join(by)}")
    return [by[n] for n in names]


def read_trusted(path) -> set[int]:
    """Frame indices listed in a trusted.txt ("timestamp frame-index" per line)."""
    out = set()
    with open(path) as f:
        for n, line in enumerate(f, 1):
            s = line.split("#")[0].split()
            if not s:
                continue
            try:
                out.add(int(s[1]))
            except (IndexError, ValueError):
                raise FrameError(f"{path}:{n}: expected 'timestamp frame-index'") from None
    return out


def read_results(run_dir) -> list[dict]:
    """The per-frame records of a run folder (results.jsonl), a torn last line skipped."""
    path = Path(run_dir) / "results.jsonl"
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def trusted_metrics(run_dir, query_dir, trusted_path) -> dict:
    """``metrics.evaluate`` over the trusted queries of a run."""
    keep = read_trusted(trusted_path)
    gt = {f.name: f.pose for f in open_frames(query_dir) if f.index in keep and f.pose is not None}
    return evaluate(read_results(run_dir), gt)


def check_alpha(text: str) -> str:
    """'auto' or a number in [0, 1], as reloc-run takes it."""
    try:
        ok = text == "auto" or 0.0 <= float(text) <= 1.0
    except ValueError:
        ok = False
    if not ok:
        raise InputError(f"--alpha must be 'auto' or a number in [0, 1], got {text!r}")
    return text


def run_dir_name(config: str, alpha, precision: str | None = None, features: str | None = None,
                 global_desc: str | None = None, engine: str | None = None) -> str:
    """A run's folder: the configuration and alpha, the models' precision unless fp32, the local
    features and the global descriptors unless the defaults (the folders of runs before there was a
    choice), so that a rerun resumes only its own kind of run."""
    return (f"{config}-alpha-{alpha}" + ("" if (precision or "fp32") == "fp32" else f"-{precision}")
            + ("" if features is None else f"-{features}") + ("" if global_desc is None else f"-{global_desc}")
            + ("" if engine in (None, "auto") else f"-{engine}"))


def run_suite(protocols: list[Protocol], out_dir, configs=("default", "baseline"), alpha="auto",
              cache_dir=None, threads: int | None = None, limit: int | None = None, log=None,
              precision: str | None = None, features: str | None = None,
              global_desc: str | None = None, engine: str | None = None) -> list[dict]:
    """Run each configuration on each protocol; one row per (protocol, configuration).

    ``precision``: the ONNX model variants the maps are built with and the queries run by (None:
    fp32), so that two variants are compared on the same frames. ``features``: the local backend
    the maps are built with (None: the default, ``default_features``); the queries use the map's.
    ``global_desc``: the maps' global descriptors (None: ``default_global``). ``engine``: what runs
    the ONNX models for the maps and the queries (None: ``auto``).

    A protocol that cannot run (a missing folder, a map that cannot be built) gives rows with its
    ``error`` and the suite goes on with the next.
    """
    log = emitter(log, "bench")
    from ..features.factory import default_features, default_global
    from ..mapping.cache import default_cache_dir, resolve_map
    from ..runner import run_queries
    cache = Path(cache_dir) if cache_dir else default_cache_dir()
    out = Path(out_dir)
    rows = []
    for p in protocols:
        try:
            mpath = resolve_map(p.map, features, global_desc, cache, threads=threads, log=log, precision=precision,
                                engine=engine)
        except (RelocError, OSError) as e:
            log(f"{p.name}: {e}")
            rows += [{"protocol": p.name, "config": c, "error": str(e)} for c in configs]
            continue
        for c in configs:
            run = out / p.name / run_dir_name(c, alpha, precision, features, global_desc, engine)
            log(f"{p.name}: {c} (alpha {alpha}) -> {run}")
            row = {"protocol": p.name, "config": c, "alpha": alpha, "models": precision or "fp32",
                   "features": features or default_features(),
                   "global": global_desc or default_global(),
                   "map": str(p.map), "query": str(p.query), "out": str(run)}
            try:
                s = run_queries(p.query, mpath, run, alpha=alpha, pose=c, cache_dir=cache, threads=threads,
                                limit=limit, log=log, precision=precision, engine=engine or "auto")
            except (RelocError, OSError) as e:
                log(f"{p.name}: {c}: {e}")
                rows.append({**row, "error": str(e)})
                continue
            m = s.get("metrics", {})
            row.update({"engine": s.get("engine"), "queries": m.get("queries", 0),
                        "full": m.get("success_5cm_5deg"), "precision": m.get("precision_5cm_5deg"),
                        "reported": m.get("reported"),
                        "full_scaled": m.get("success_scaled"), "precision_scaled": m.get("precision_scaled"),
                        "length_scale": m.get("length_scale"),
                        "median_rot_deg": m.get("median_rotation_deg"),
                        "median_trans_cm": m.get("median_translation_cm")})
            gt = {f.name: f.pose for f in open_frames(p.query) if f.pose is not None}
            cov = covariance_coverage(read_results(run), gt)
            row.update({"covariance_poses": cov["poses"], "inside_95_position": cov["position"],
                        "inside_95_rotation": cov["rotation"]})
            if p.trusted is not None:
                t = trusted_metrics(run, p.query, p.trusted)
                keep = read_trusted(p.trusted)
                tc = covariance_coverage(read_results(run), {f.name: f.pose for f in open_frames(p.query)
                                                            if f.index in keep and f.pose is not None})
                row.update({"trusted_queries": t["queries"], "trusted_full": t["success_5cm_5deg"],
                            "trusted_inside_95_position": tc["position"]})
            rows.append(row)
    return rows


def _pct(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f} %"


def _deg(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return "inf" if math.isinf(v) else f"{v:.2f}"


def suite_table(rows: list[dict], configs) -> str:
    """One markdown row per protocol, with the map's scale (``Localizer.map_scale``); for each
    configuration full success, precision, reported, median rotation error, the share of reported
    positions inside their covariance's 95 % ellipsoid (``metrics.covariance_coverage``), full
    success at 5 cm times the scale, and the trusted queries' full success where any protocol has them."""
    trusted = any("trusted_full" in r for r in rows)
    cols = (["full", "precision", "reported", "med rot deg", "inside 95 %", "full 5cm x scale"]
            + (["trusted full"] if trusted else []))
    head = ["protocol", "n", "scale"] + [f"{c} {k}" for c in configs for k in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    by = {}
    for r in rows:
        by.setdefault(r["protocol"], {})[r["config"]] = r
    for name, per in by.items():
        n = next((str(r["queries"]) for r in per.values() if "queries" in r), "-")
        ls = next((r["length_scale"] for r in per.values() if r.get("length_scale") is not None), None)
        cells = [name, n, "-" if ls is None else f"{ls:.2f}"]
        for c in configs:
            r = per.get(c, {})
            if "error" in r:
                cells += ["error"] + ["-"] * (len(cols) - 1)
                continue
            cells += [_pct(r.get("full")), _pct(r.get("precision")), _pct(r.get("reported")),
                      _deg(r.get("median_rot_deg")), _pct(r.get("inside_95_position")), _pct(r.get("full_scaled"))]
            if trusted:
                cells.append(f"{_pct(r['trusted_full'])} of {r['trusted_queries']}" if "trusted_full" in r else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
