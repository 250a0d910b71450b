#!/usr/bin/env bash
# RL-07 fuzz campaign (docs/reliability.md §6): every test of tests/test_fuzz.py under the Hypothesis `campaign`
# profile (10,000 new random examples per property test, tests/conftest.py), niced, then the figures (examples,
# crashes, wall time per test) in deploy/results/fuzz/fuzz_campaign.md. Exit status: pytest's (non-zero when a
# property failed: a crash to fix).
# Usage (from anywhere): deploy/campaigns/fuzz.sh [OUT_MD]    PYTHON=... to use another interpreter than .venv's.
# Takes about half an hour on two shared cores.
set -euo pipefail
cd "$(dirname "$0")/../.."
out=${1:-deploy/results/fuzz/fuzz_campaign.md}
py=${PYTHON:-.venv/bin/python}
profile=${HYPOTHESIS_PROFILE:-campaign}  # `ci` for a quick try of this script
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
start=$(date +%s)
set +e
HYPOTHESIS_PROFILE=$profile nice -n 10 "$py" -m pytest tests/test_fuzz.py -p no:cacheprovider -q -rA \
    --timeout 7200 --hypothesis-show-statistics --junitxml="$work/junit.xml" >"$work/pytest.log" 2>&1
rc=$?
set -e
end=$(date +%s)
mkdir -p "$(dirname "$out")"
cp "$work/pytest.log" "${out%.md}.pytest.log"  # pytest's own output (statistics per test), kept with the figures
[ -f "$work/junit.xml" ] || echo '<testsuites/>' >"$work/junit.xml"  # pytest died (killed): the log says where
"$py" - "$work/pytest.log" "$work/junit.xml" "$out" "$rc" "$start" "$end" "$profile" <<'EOF'
"""Write the campaign's markdown from pytest's junit XML (outcome and time per test) and Hypothesis' statistics
(examples per phase)."""
import os
import platform
import re
import sys
import time
import xml.etree.ElementTree as ET

import hypothesis

log_path, junit_path, out_path, rc, start, end, profile = sys.argv[1:]
log = open(log_path, encoding="utf-8").read()

stats: dict[str, dict[str, int]] = {}
stopped: dict[str, str] = {}
for block in re.split(r"\n(?=tests/test_fuzz\.py::)", log):
    head = re.match(r"tests/test_fuzz\.py::(\w+):", block)
    if not head:
        continue
    name = head.group(1)
    gen = re.search(r"during generate phase.*?\n((?:    .*\n?)*)", block)
    counts = {"passing": 0, "failing": 0, "invalid": 0}
    if gen:
        m = re.search(r"(\d+) passing, (\d+) failing, and (\d+) invalid", gen.group(1))
        if m:
            counts = dict(zip(counts, map(int, m.groups()), strict=True))
    reuse = re.search(r"during reuse phase.*?\n((?:    .*\n?)*)", block)
    if reuse and (m := re.search(r"(\d+) passing, (\d+) failing", reuse.group(1))):
        counts["passing"] += int(m.group(1))
        counts["failing"] += int(m.group(2))
    stats[name] = counts
    s = re.search(r"Stopped because (.*)", block)
    stopped[name] = s.group(1).strip() if s else ""

rows = []
for case in ET.parse(junit_path).getroot().iter("testcase"):
    name = case.get("name", "")
    t = float(case.get("time", "0"))
    outcome = "passed"
    if case.find("failure") is not None or case.find("error") is not None:
        outcome = "FAILED"
    elif (sk := case.find("skipped")) is not None:
        outcome = "xfail (known crash)" if "xfail" in (sk.get("type", "") + sk.get("message", "")).lower() else "skipped"
    rows.append((name, t, outcome))

lines = [
    f"# RL-07 fuzz campaign (docs/reliability.md §6; tests/test_fuzz.py, Hypothesis `{profile}` profile)",
    "",
    f"Written by `deploy/campaigns/fuzz.sh` on {time.strftime('%Y-%m-%d %H:%M', time.localtime(int(end)))}: "
    f"Hypothesis {hypothesis.__version__}, Python {platform.python_version()}, {os.cpu_count()} CPU cores "
    "(shared, run under `nice -n 10`). Examples are new random ones each run (the `ci` profile runs 200 per test, "
    "the same ones every time).",
    "",
    "| test | examples run | failing | invalid (filtered) | time [s] | outcome | stopped because |",
    "|---|---:|---:|---:|---:|---|---|",
]
total_ex = total_fail = 0
crashes = []
for name, t, outcome in rows:
    s = stats.get(name)
    ex = s["passing"] + s["failing"] if s else None
    if s:
        total_ex += ex
        total_fail += s["failing"]
    if outcome == "FAILED":
        crashes.append(name)
    lines.append(f"| `{name}` | {ex if ex is not None else 'one case'} | {s['failing'] if s else '-'} | "
                 f"{s['invalid'] if s else '-'} | {t:.1f} | {outcome} | {stopped.get(name, '')} |")
wall = int(end) - int(start)
lines += [
    "",
    f"**Total: {total_ex} Hypothesis examples over {sum(1 for n in stats)} property tests, "
    f"{len(crashes)} failing tests (crashes or broken properties), wall time {wall} s ({wall / 60:.1f} min); "
    f"pytest exit status {rc}.**",
    "",
    "Failing tests: " + (", ".join(f"`{c}`" for c in crashes) if crashes else "none") + ".",
    "",
    "The `xfail (known crash)` rows are strict-xfail reproductions of crashes the fuzzing found and that are not "
    "fixed yet (in services/ or shared/msgs/models.py: reported, not fixed by the fuzz work; the reason of each is "
    "in pytest's summary below); crashes fixed since have plain regression tests (the last rows). A property test "
    "keeps its inputs out of a known crash's way only while that crash is not fixed (see its strategy's docstring).",
    "",
]
summary = re.search(r"=+ short test summary info =+\n(.*)", log, re.S)
if summary:
    lines += ["pytest's summary:", "", "```", summary.group(1).strip()[-8000:], "```", ""]
open(out_path, "w", encoding="utf-8").write("\n".join(lines))
print("\n".join(lines[5:]))
EOF
exit "$rc"
