# source me: `snapshot` packs what this call has finished so far into $OUT, run from the repo root:
#   results.tgz            experiments/results (unpack in the repo root and commit)
#   run_state/NAME.tgz     the newest GRPO run's run.json, metrics.jsonl and highest checkpoint
#                          (commit as experiments/run_state/NAME.tgz; repacked only when changed,
#                          or always with `snapshot force`)
# Each archive is written under a name of its own and then renamed, so a call killed mid-pack (its
# device time ran out) still returns the last whole one (and the cut one, as NAME.PID.tmp). Every
# packed file is written atomically or read as far as it is whole (a JSON line cut short is
# skipped; a resume rebuilds the log from the checkpoint), so a snapshot taken while the run goes
# on resumes like a run killed at that moment.
_pack() {  # _pack ARCHIVE FILES...: tar to a private name, stamp it with the time tar started
  local out="$1" tmp="$1.$BASHPID.tmp" start rc; shift
  start=$(date +%s.%N)
  tar czf "$tmp" --exclude='*.tmp' "$@"; rc=$?
  # rc 1: a file grew while read (an appended log); the archive is whole, its last line may be cut
  if [ $rc -le 1 ] && touch -d "@$start" "$tmp" && mv "$tmp" "$out"; then return 0; fi
  rm -f "$tmp"; return 1
}

snapshot() {
  [ -d experiments/results ] && _pack "$OUT/results.tgz" experiments/results && mkdir -p runs && \
    cp "$OUT/results.tgz" runs/results-last.tgz.tmp && mv runs/results-last.tgz.tmp runs/results-last.tgz
  local d top name archive files=()
  d=$(ls -td runs/main/*/ 2>/dev/null | head -1)
  [ -n "$d" ] || return 0
  d=${d%/}; name=$(basename "$d"); archive="$OUT/run_state/$name.tgz"
  top=$(ls "$d/checkpoints" 2>/dev/null | grep -E '^[0-9]+$' | sort -n | tail -1)
  for f in "$d/run.json" "$d/metrics.jsonl" ${top:+"$d/checkpoints/$top"}; do [ -e "$f" ] && files+=("$f"); done
  [ ${#files[@]} -gt 0 ] || return 0
  # changed: a file written since the last pack began, or a checkpoint renamed into checkpoints/
  # (orbax's rename leaves the step directory's own time as it was, not its parent's)
  if [ "$1" = force ] || [ ! -e "$archive" ] || \
     [ -n "$(find "${files[@]}" "$d/checkpoints" -newer "$archive" -print -quit 2>/dev/null)" ]; then
    mkdir -p "$OUT/run_state" && _pack "$archive" "${files[@]}"
  fi
}

# snapshot_every SECONDS: snapshots in the background (its pid in $!); `kill PID; wait PID`
# stops it at once, or after the snapshot under way
snapshot_every() {
  # a TERM ends the wait at once; the sleep left behind holds no pipe open (the call would wait)
  ( stop=; trap 'stop=1' TERM
    while [ -z "$stop" ]; do
      sleep "$1" >/dev/null 2>&1 & sl=$!; [ -n "$stop" ] && kill $sl; wait $sl
      [ -z "$stop" ] && snapshot
    done
    exit 0 ) &
}

# restore_results: on a warm machine, what its last call packed (runs/results-last.tgz) and the
# carried tree lacks (the carried files replace the machine's: a tree not updated with the last
# call's results.tgz first would drop that call's work). Only when the carried jobs log is the
# start of the machine's (the tree lacks the last call, nothing more): then its missing lines, and
# the evaluation files missing here or older here, come back; else nothing, with a warning (an
# edit made on purpose is kept).
restore_results() {
  [ -e runs/results-last.tgz ] || return 0
  rm -rf /tmp/results-last && mkdir -p /tmp/results-last && tar xzf runs/results-last.tgz -C /tmp/results-last || return 0
  python - <<'PY'
import os, shutil
last, log = "/tmp/results-last", "experiments/results/jobs.jsonl"
read = lambda p: open(p).read().splitlines() if os.path.exists(p) else []
ours, theirs = read(log), read(os.path.join(last, log))
if ours != theirs[:len(ours)]:
    print("restore_results: WARNING the carried jobs log is not the start of this machine's last one; nothing restored")
    raise SystemExit
for d, _, files in os.walk(os.path.join(last, "experiments/results")):
    for f in files:
        src = os.path.join(d, f)
        dst = os.path.relpath(src, last)
        if dst != log and (not os.path.exists(dst) or os.path.getmtime(dst) < os.path.getmtime(src)):
            os.makedirs(os.path.dirname(dst), exist_ok=True)
            shutil.copy2(src, dst)
            print("restored from this machine's last call:", dst)
if len(theirs) > len(ours):
    with open(log, "a") as fh:
        fh.write("".join(l + "\n" for l in theirs[len(ours):]))
    print(f"restored {len(theirs) - len(ours)} jobs-log line(s) from this machine's last call")
PY
}
