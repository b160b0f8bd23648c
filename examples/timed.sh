# Sourced by the pre-training scripts: `timed NAME command...` runs the command under
# /usr/bin/time -v, its report in $LOG/NAME.time, and prints the wall time and peak memory.
timed() {
  local name=$1; shift
  /usr/bin/time -v -o "$LOG/$name.time" "$@" 2>&1 | tail -n 3
  grep -E 'Elapsed|Maximum resident' "$LOG/$name.time"
}
