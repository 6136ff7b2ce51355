# Sourced by scripts/main.sh and scripts/reproduce_mini.sh.
# again CMD...: CMD, rerun (up to 3 times in all) when a signal killed it. Every paravla stage
# these scripts run (eval, demos record, train, the probes) writes as it goes and resumes where it
# stopped, so a crash costs only the unfinished episodes or the steps since the last checkpoint.
# Debian 12's GL rasteriser (Mesa 22.3.6 swrast_dri.so) segfaults now and then in a render thread
# after hours of recording or evaluation (docs/reproduction.md, "The recipe"); any other failure
# is returned.
again() {
  local try rc=0
  for try in 1 2 3; do
    "$@" && return 0
    rc=$?
    [ "$rc" -gt 128 ] || return "$rc"
    [ "$try" -lt 3 ] && echo "!! $1 ${2:-} killed by signal $((rc - 128)); resuming" >&2
  done
  return "$rc"
}
