"""Per worker and per file, from suitestats.py's TSVs: wall, CPU, compiles, trace seconds; each
worker's span (its first test's start to its last test's end) is its critical path.
    python critical_path.py DIR [N]   # N slowest tests too"""
import collections, csv, glob, os, sys

rows = []
for fn in sorted(glob.glob(os.path.join(sys.argv[1], "*.tsv"))):
    with open(fn) as f:
        rows += list(csv.DictReader(f, delimiter="\t"))
for r in rows:
    for k in ("start", "end", "wall", "cpu", "compile_s", "trace_s"):
        r[k] = float(r[k])
    r["compiles"] = int(r["compiles"])
t0 = min(r["start"] for r in rows)
files = collections.defaultdict(lambda: dict(wall=0.0, cpu=0.0, compiles=0, compile_s=0.0, trace_s=0.0, n=0))
for r in rows:
    f = files[(r["worker"], r["nodeid"].split("::")[0])]
    f["n"] += 1; f["start"] = min(f.get("start", 1e20), r["start"])
    for k in ("wall", "cpu", "compiles", "compile_s", "trace_s"):
        f[k] += r[k]
for w in sorted({r["worker"] for r in rows}):
    wr = [r for r in rows if r["worker"] == w]
    print(f"== {w}: {len(wr)} tests, span {max(r['end'] for r in wr) - t0:.0f} s after the first start, "
          f"wall sum {sum(r['wall'] for r in wr):.0f} s, CPU {sum(r['cpu'] for r in wr):.0f} s")
fl = sorted(files.items(), key=lambda kv: -kv[1]["wall"])
print(f"{'wall':>7} {'cpu':>7} {'comp':>5} {'comp_s':>7} {'trace_s':>7} {'n':>4}  worker file (start)")
for (w, fn), f in fl:
    print(f"{f['wall']:7.1f} {f['cpu']:7.1f} {f['compiles']:5d} {f['compile_s']:7.1f} {f['trace_s']:7.1f} {f['n']:4d}  {w} {fn} ({f['start'] - t0:.0f})")
print(f"total wall {sum(f['wall'] for f in files.values()):.0f}  cpu {sum(f['cpu'] for f in files.values()):.0f}")
n = int(sys.argv[2]) if len(sys.argv) > 2 else 0
for r in sorted(rows, key=lambda r: -r["wall"])[:n]:
    print(f"{r['wall']:7.1f} wall {r['cpu']:7.1f} cpu {r['compiles']:4d} comp {r['compile_s']:6.1f} c_s {r['trace_s']:6.1f} t_s  {r['nodeid']}")
