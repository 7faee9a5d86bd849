#!/usr/bin/env bash
# Run the whole test suite, serially, in two pytest processes.
#
# djitellopy binds UDP 8889, 8890 and 11111 on all interfaces once per
# process and never lets go. Tests that use djitellopy in the pytest process
# itself are marked `tello` and run in a second process of their own; tests
# that start a child process using djitellopy (the `fly` command end to end)
# run in the first, whose own process never binds those ports.
set -uo pipefail
cd "$(dirname "$0")/.."

python -m pytest -m "not tello" "$@"
first=$?
python -m pytest -m tello "$@"
second=$?
[ "$second" -eq 5 ] && second=0  # no test selected in this group is not a failure
[ "$first" -eq 5 ] && { echo "no test collected outside the 'tello' group"; exit 1; }
exit $(( first != 0 ? first : second ))
