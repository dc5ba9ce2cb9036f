# source me: `snapshot` packs what this call has finished so far into $OUT, run from the repo root:
#   results.tgz            experiments/results (unpack in the repo root and commit)
#   run_state/NAME.tgz     the newest GRPO run's run.json, metrics.jsonl and highest checkpoint
#                          (commit as experiments/run_state/NAME.tgz; repacked only when changed)
# Each archive is written under a name of its own and then renamed, so a call killed mid-pack (its
# device time ran out) still returns the last whole one. Every packed file is written atomically or
# read as far as it is whole (a JSON line cut short is skipped; a resume rebuilds the log from the
# checkpoint), so a snapshot taken while the run goes on resumes like a run killed at that moment.
_pack() {  # _pack ARCHIVE FILES...: tar to a private name, then rename over ARCHIVE
  local tmp="$1.$BASHPID.tmp" out="$1"; shift
  tar czf "$tmp" --exclude='*.tmp' "$@" && mv "$tmp" "$out" || { rm -f "$tmp"; return 1; }
}

snapshot() {
  [ -d experiments/results ] && _pack "$OUT/results.tgz" experiments/results
  local d top name files
  d=$(ls -td runs/main/*/ 2>/dev/null | head -1)
  [ -n "$d" ] || return 0
  d=${d%/}; name=$(basename "$d")
  top=$(ls "$d/checkpoints" 2>/dev/null | grep -E '^[0-9]+$' | sort -n | tail -1)
  files=$(for f in "$d/run.json" "$d/metrics.jsonl" ${top:+"$d/checkpoints/$top"}; do [ -e "$f" ] && echo "$f"; done)
  [ -n "$files" ] || return 0  # before iteration 0 ends only run.json exists
  mkdir -p "$OUT/run_state"
  local archive="$OUT/run_state/$name.tgz"
  if [ ! -e "$archive" ] || [ -n "$(find $files -newer "$archive" -print -quit)" ]; then
    _pack "$archive" $files
  fi
}

# snapshot_every SECONDS: snapshots in the background (its pid in $!); stop it with
# `kill PID; wait PID`, which lets a snapshot under way finish first
snapshot_every() {
  ( stop=; trap 'stop=1' TERM
    while [ -z "$stop" ]; do sleep "$1" & wait $!; [ -z "$stop" ] && snapshot; done ) &
}
