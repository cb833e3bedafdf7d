"""The figures of docs/RESULTS.md and docs/PERFORMANCE.md, generated from the committed result
files (`python -m sc3k_core.evaluation.report`; `--check` fails when a document and its files
disagree, which the test suite runs).

A generated block in a document reads
    <!-- generated: NAME -->
    ...table...
    <!-- /generated -->
and NAME is one of BLOCKS: the file it is made from (relative to docs/) and the function that
renders it. Every result file records the checkpoint's SHA-256 (sc3k-eval, sc3k-bench), and
every table says which file and model bytes it came from, so a number is tied to the model.
Figures outside these blocks are hand measurements, each marked with its command.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import re
import sys


DOCS = ("RESULTS.md", "PERFORMANCE.md")
_BLOCK = re.compile(r"(<!-- generated: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /generated -->)",
                    re.S)


def _f(v, digits: int = 1) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def _source(data: dict, path: str) -> str:
    sha = data.get("model_sha256", "")
    machine = data.get("machine") or {}
    cpu = machine.get("cpu_model", "")
    isa = machine.get("cpu_isa", "")
    where = f"; {cpu} ({isa})" if cpu else ""
    return f"_From `docs/{path}` (model SHA-256 `{sha[:12]}`{where})._"


DEPLOYMENT_ROWS = (("so3_whole", "whole, any orientation, clean"),
                   ("so3_whole_n0.01_p1024", "whole, sigma 0.01 + 1,024 points"),
                   ("table_partial_n0.005", "partial, table, sigma 0.005"),
                   ("table_partial_n0.005_up", "partial, table, up prior"),
                   ("so3_partial_n0.005", "partial, any viewpoint, sigma 0.005"))


def deployment(data: dict, path: str) -> str:
    """The deployment rows: the published pose per view (what a robot acts on) and per pair
    of views, SC3K's keypoint pairs, keypoint quality."""
    r = data["results"]
    L = ["| condition | per view: within 10 sym % / median sym deg / flips sym % | pairs of "
         "views (published poses): flips sym % / within 10 sym % / strict median deg | pairs "
         "(keypoint Procrustes): flips sym % / within 10 sym % | Inc@0.1 / Cov / DAS |",
         "|---|---|---|---|---|"]
    for key, label in DEPLOYMENT_ROWS:
        if key not in r:
            continue
        c = r[key]
        das = _f(c.get("das_das")) if key == "so3_whole" else "-"
        L.append(f"| {label} | {_f(c.get('view_within_10_sym'))} / "
                 f"{_f(c.get('view_error_median_deg_sym'), 2)} / {_f(c.get('view_flip_rate_sym'))}"
                 f" | {_f(c.get('flip_rate_sym'))} / {_f(c.get('within_10_sym'))} / "
                 f"{_f(c.get('pose_err_median_deg'), 2)} | {_f(c.get('kp_flip_rate_sym'))} / "
                 f"{_f(c.get('kp_within_10_sym'))} | {_f(c.get('inclusivity_0.1'))} / "
                 f"{_f(c.get('coverage'))} / {das} |")
    n = data.get("dataset", {}).get("objects")
    L += ["", f"{n} objects ({data.get('dataset', {}).get('split')} split), "
          f"{data.get('rotations_per_object')} views each, seed {data.get('seed')}. "
          + _source(data, path)]
    return "\n".join(L)


def promise(data: dict, path: str) -> str:
    """What a published pose promises, per deployment condition: the views within the promise
    (and strictly), what the checkpoint's default gate publishes and how many of those break
    the promise, and the field's metrics (BOP, NOCS, ADD-S)."""
    r, p = data["results"], data.get("promise", {})
    L = ["| condition | per view within 10 deg: promise % / strict % | default gate: published "
         "% / off the promise % (count) / strictly off % | BOP MSSD recall % | NOCS-style "
         "5 / 10 deg % | ADD-S < 0.1 d % |", "|---|---|---|---|---|---|"]
    for key, label in DEPLOYMENT_ROWS:
        c = r.get(key)
        if not c or "view_within_10_promise" not in c:
            continue
        d = c.get("trust_default", {})
        off = round(d.get("risk", 0.0) * d.get("published", 0) / 100.0)
        L.append(f"| {label} | {_f(c['view_within_10_promise'])} / "
                 f"{_f(c.get('view_within_10_sym'))} | {_f(d.get('coverage'))} / "
                 f"{_f(d.get('risk'), 2)} ({off}) / {_f(d.get('strict_risk'), 2)} | "
                 f"{_f(c.get('bop_mssd_recall'))} | {_f(c.get('nocs_5deg'))} / "
                 f"{_f(c.get('nocs_10deg'))} | {_f(c.get('adds_01d'))} |")
    n = data.get("dataset", {}).get("objects")
    L += ["", f"{n} objects ({data.get('dataset', {}).get('split')} split), "
          f"{data.get('rotations_per_object')} views each, seed {data.get('seed')}; a "
          f"published pose is {_promise_of(p)}; default gate min_pose_confidence "
          f"{p.get('min_pose_confidence', float('nan')):g}{_up_threshold(p)}. "
          + _source(data, path)]
    return "\n".join(L)


def promise_line(turns, turns_up) -> str:
    """What the node's published pose promises with this model: the turns it is modulo
    without a gravity prior and, where they differ, with one (up_axis set)."""
    def modulo(names):
        turns = " and the turn" + ("s" if len(names) > 1 else "") + " about " + ", ".join(names)
        return "modulo the object's own symmetry" + (turns if names else "")
    text = f"within 10 degrees of the truth {modulo(turns)}"
    if tuple(turns_up) != tuple(turns):
        text += f"; with up_axis set, {modulo(turns_up)}"
    return text


def _promise_of(promise: dict) -> str:
    """promise_line of a results.json's promise (one written before turns_up: its turns)."""
    turns = promise.get("turns", [])
    return promise_line(turns, promise.get("turns_up", turns))


def _up_threshold(promise: dict) -> str:
    """The gate's threshold with a gravity prior, where it differs from the one without."""
    up, plain = promise.get("min_pose_confidence_up"), promise.get("min_pose_confidence")
    return "" if up is None or up == plain else f" ({up:g} with the up prior)"


def trust(data: dict, path: str) -> str:
    """The trust gate's risk and coverage per deployment condition at the thresholds swept."""
    r = data["results"]
    sweep = next(iter(r.values())).get("trust_sweep", {})
    thresholds = [t for t in sweep if float(t) in (0.0, 0.5, 0.8, 0.9, 0.95, 0.99, 0.995)]
    # The checkpoint's own threshold (the node's default gate), where the file has it.
    default = next(iter(r.values())).get("trust_default")
    # the threshold without the up prior names the column (a file without it: the first row's)
    promise = data.get("promise", {})
    plain = promise.get("min_pose_confidence", None if default is None else default["threshold"])
    extra = [] if default is None else \
        [f"default, conf >= {plain:g}{_up_threshold(promise)}: published % / > 10 deg off % "
         "(count)"]
    best = next(iter(r.values())).get("trust_best")
    if best is not None:
        extra.append(f"most publishable at <= {best['max_risk']:g} % off, threshold chosen on "
                     "these views: conf % / best single signal %")
    L = ["| condition | " + " | ".join([f"conf >= {t}: published % / > 10 deg off %"
                                        for t in thresholds] + extra) + " |",
         "|---|" + "---|" * (len(thresholds) + len(extra))]
    for key, label in DEPLOYMENT_ROWS:
        if key not in r or "trust_sweep" not in r[key]:
            continue
        s, d = r[key]["trust_sweep"], r[key].get("trust_default")
        cells = [f"{s[t]['coverage']:.1f} / {s[t]['risk']:.2f}" for t in thresholds]
        if default is not None:
            cells.append(f"{d['coverage']:.1f} / {d['risk']:.2f} ({d['published']})" if d
                         else "-")
        if best is not None:
            cells.append(_best_gate_cell(r[key].get("trust_best")))
        L.append(f"| {label} | " + " | ".join(cells) + " |")
    L += ["", _source(data, path)]
    return "\n".join(L)


def _best_gate_cell(best: dict | None) -> str:
    """evaluate.best_gate_coverage's answer: the calibrated confidence's coverage and the best
    raw signal's (named)."""
    if not best:
        return "-"
    signals = {k: v for k, v in best.items() if k not in ("max_risk", "pose_confidence")}
    name = max(signals, key=lambda k: signals[k]["coverage"]) if signals else None
    tail = f" / {signals[name]['coverage']:.1f} ({name.replace('_', ' ')})" if name else ""
    return f"{best['pose_confidence']['coverage']:.1f}{tail}"


def ceiling(data: dict, path: str) -> str:
    from sc3k_core.evaluation.ceiling import ceiling_table
    d = data["dataset"]
    return (ceiling_table(data["ceilings"]) + f"\n\n{d['objects']} objects ({d['split']} split), "
            f"{data['rotations_per_object']} views each. " + _source(data, path))


def streams(data: dict, path: str) -> str:
    from sc3k_core.evaluation.evaluate import streams_table
    return streams_table(data["streams"]) + "\n\n" + _source(data, path)


def sweeps(data: dict, path: str) -> str:
    r = data["results"]
    L = ["| condition | Inc@0.1 | Cov | DAS | ME | pairs: flips sym % | within 10 sym % |",
         "|---|---|---|---|---|---|---|"]
    for key, c in r.items():
        L.append(f"| {key} | {_f(c.get('inclusivity_0.1'))} | {_f(c.get('coverage'))} | "
                 f"{_f(c.get('das_das'))} | {_f(c.get('me_mean'), 3)} | "
                 f"{_f(c.get('flip_rate_sym'))} | {_f(c.get('within_10_sym'))} |")
    return "\n".join(L + ["", _source(data, path)])


def bench_targets(data: dict, path: str) -> str:
    """The latency targets' rows of one bench run."""
    node, multi, tt = data.get("node", {}), data.get("multi_object", {}), data.get("turntable", {})
    rt = node.get("round_trip", {})
    ten = multi.get("objects", {}).get("10", {})
    tt_rows = [tt[k] for k in ("whole_tracking", "partial_tracking") if k in tt]
    answered = f"{sum(r['answered'] for r in tt_rows)} / {sum(r['sent'] for r in tt_rows)}" \
        if tt_rows else "-"
    L = ["| what | p50 ms (blocks) |", "|---|---|"]
    for size, label in (("2048", "node, one 2,048-point cloud"),
                        ("50000", "node, one 50k-point cloud")):
        t = rt.get(size, {})
        blocks = ", ".join(f"{v:.1f}" for v in t.get("repeats", {}).get("p50_ms", []))
        L.append(f"| {label} | {_f(t.get('p50_ms'))} ({blocks}) |")
    L.append(f"| 10 objects x 3,000 points in one message, default settings | "
             f"{_f(ten.get('p50_ms'))} |")
    L.append(f"| 15 Hz partial and whole turntable streams, tracking on: answered | {answered} |")
    return "\n".join(L + ["", _source(data, path)])


BLOCKS = {
    "deployment": ("results_deployment/results.json", deployment),
    "deployment-pca-learned": ("results_deployment_pca_learned/results.json", deployment),
    "deployment-quick": ("results_deployment_quick/results.json", deployment),
    "deployment-seed1": ("results_deployment_seed1/results.json", deployment),
    "deployment-12views": ("results_deployment_12/results.json", deployment),
    "trust": ("results_deployment/results.json", trust),
    "promise": ("results_deployment/results.json", promise),
    "promise-seed1": ("results_deployment_seed1/results.json", promise),
    "promise-val": ("results_trust_val/results.json", promise),
    "promise-airplane": ("results_airplane/results.json", promise),
    "trust-val": ("results_trust_val/results.json", trust),
    "ceiling": ("results_ceiling/ceiling.json", ceiling),
    "streams": ("results_deployment/results.json", streams),
    "sweeps": ("results/results.json", sweeps),
    "airplane": ("results_airplane/results.json", deployment),
    "airplane-all": ("results_airplane_all/results.json", deployment),
    "bench": ("bench/bench.json", bench_targets),
}


def render(name: str, docs: Path) -> str:
    path, fn = BLOCKS[name]
    file = docs / path
    if not file.is_file():
        return f"_Not measured yet: `docs/{path}` is missing._"
    return fn(json.loads(file.read_text()), path)


def update(text: str, docs: Path) -> tuple[str, list[str]]:
    """text with every generated block rendered anew -> (new text, names that changed)."""
    changed = []

    def sub(m):
        body = render(m.group("name"), docs).rstrip("\n") + "\n"
        if body != m.group("body"):
            changed.append(m.group("name"))
        return m.group(1) + body + m.group(4)
    unknown = [m.group("name") for m in _BLOCK.finditer(text) if m.group("name") not in BLOCKS]
    if unknown:
        raise ValueError(f"unknown generated block(s): {', '.join(unknown)}")
    return _BLOCK.sub(sub, text), changed


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sc3k_core.evaluation.report",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--docs", default="docs", help="the docs folder")
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 when a "
                    "generated block differs from its file")
    args = ap.parse_args(argv)
    docs = Path(args.docs)
    stale = []
    for name in DOCS:
        doc = docs / name
        text, changed = update(doc.read_text(), docs)
        stale += [f"{name}: {c}" for c in changed]
        if changed and not args.check:
            doc.write_text(text)
    if stale:
        verb = "out of date" if args.check else "updated"
        print(f"{verb}: {', '.join(stale)}", file=sys.stderr)
    return 1 if stale and args.check else 0


if __name__ == "__main__":
    sys.exit(main())
