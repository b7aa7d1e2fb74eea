"""Where a kernel's warps wait, by SASS instruction: reads the source page Nsight Compute prints for one profiled
kernel (`ncu -i REPORT --page source --print-source sass --csv`) and sums its stall samples by opcode, then lists
the instructions with the most samples. device_run.sh's `ncusrc` stage runs it on the GPU machine.

    python benchmarks/ncu_source_summary.py source.csv [--top 30]
"""

import argparse
import collections
import csv
import io
import sys


def read_rows(text):
    """The CSV rows of ncu's source page (it may print a header line or two before the table)."""
    lines = text.splitlines()
    start = next((n for n, line in enumerate(lines) if '"Source"' in line or line.startswith('"Address"')), None)
    if start is None:
        raise SystemExit("no source table (a line naming the \"Source\" column) in the input")
    return list(csv.DictReader(io.StringIO("\n".join(lines[start:]))))


def number(text):
    try:
        return float(str(text).replace(",", ""))
    except ValueError:
        return 0.0


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("csv", help="the source page as CSV ('-': standard input)")
    parser.add_argument("--top", type=int, default=30)
    args = parser.parse_args(argv)
    text = sys.stdin.read() if args.csv == "-" else open(args.csv).read()
    rows = read_rows(text)
    columns = list(rows[0]) if rows else []
    samples = next((c for c in columns if "Stall Sampling (All" in c), None)
    if samples is None:
        raise SystemExit(f"no stall-sampling column among {columns}")
    by_opcode = collections.Counter()
    for row in rows:
        words = row["Source"].split()
        if words and words[0].startswith("@"):  # a predicate guard: the opcode follows it
            words = words[1:]
        by_opcode[words[0].split(".")[0] if words else "?"] += number(row[samples])
    total = sum(by_opcode.values()) or 1.0
    print(f"{len(rows)} instructions, {total:.0f} stall samples ({samples})")
    for opcode, count in by_opcode.most_common(20):
        print(f"  {opcode:<12} {count:9.0f}  {100 * count / total:5.1f} %")
    print(f"top {args.top} instructions:")
    for row in sorted(rows, key=lambda row: -number(row[samples]))[:args.top]:
        print(f"  {number(row[samples]):8.0f}  {row.get('Address', '')}  {row['Source'][:90]}")


if __name__ == "__main__":
    main()
