#!/bin/sh
# Stage 2 of the dualbeacon vcan guest: PID 1 after switch_root into
# "host root (9p, read-only) + tmpfs overlay".  Brings up vcan0 and runs the
# guest runner with the checkout's Python, then powers the guest off.
#   $1 checkout   $2 python   $3 mode (smoke|test|direct: run `dualbeacon vcan test` itself,
#   which finds vcan0 and takes its no-VM path: a self-check of that path)
# Results go to /vcan_results (the host's writable 9p share); progress to the
# serial console.  Lines starting with "VCAN-" are read by tools/vcan.py.
CHECKOUT="$1"
PYTHON="$2"
MODE="${3:-test}"
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
# HOME stays the host's (read through the overlay, writes land in the guest's tmpfs): so
# matplotlib (imported by the cantools CLI) reuses the host's font cache instead of
# rebuilding it under TCG.
export HOME=/root  # the guest runs as root (the kernel hands PID 1 HOME=/)

off() {
    sync
    echo o > /proc/sysrq-trigger
    sleep 10
}

fail() {
    echo "VCAN-STAGE2-FAIL: $*"
    off
}

uptime_s() { cut -d' ' -f1 /proc/uptime; }

# Fresh writable scratch at /vcan_tmp (TMPDIR). /tmp is left as the overlay shows it
# (host /tmp, writes to tmpfs): the checkout itself may live under the host's /tmp.
mkdir -p /vcan_tmp
mount -t tmpfs -o size=256m tmpfs /vcan_tmp || fail "mount tmpfs /vcan_tmp"
export TMPDIR=/vcan_tmp
mount -t tmpfs tmpfs /run 2>/dev/null
mkdir -p /dev/shm /dev/pts
mount -t tmpfs tmpfs /dev/shm 2>/dev/null
mount -t devpts devpts /dev/pts 2>/dev/null
ip link set lo up

# modprobe when the host has kmod (the modules are normally insmod'ed by the
# initramfs already, so this is a no-op then); busybox otherwise.
if command -v modprobe >/dev/null 2>&1; then
    modprobe -a can can_raw vcan || echo "VCAN-STAGE2: modprobe failed (modules from the initramfs are used)"
fi
ip link add dev vcan0 type vcan || fail "ip link add dev vcan0 type vcan"
ip link set up vcan0 || fail "ip link set up vcan0"
echo "VCAN-STAGE2: vcan0 up at $(uptime_s) s: $(ip -brief link show vcan0 2>/dev/null | tr -s ' ')"

cd "$CHECKOUT" || fail "cd $CHECKOUT"
export PYTHONDONTWRITEBYTECODE=1
export PYTHONUNBUFFERED=1
export NUMBA_CACHE_DIR=/vcan_tmp/numba-cache
export MPLBACKEND=Agg
export HYPOTHESIS_STORAGE_DIRECTORY=/tmp/hypothesis
# The guest has no network but lo, so the test session needs no private namespace
# (and vcan0 must stay visible to the tests).
export DUALBEACON_TEST_NO_NETNS=1
export DUALBEACON_VCAN_GUEST=1

if [ "$MODE" = "direct" ]; then
    # Self-check of the "host kernel has vcan0" path: the guest is such a host.
    "$PYTHON" -m tools.cli vcan test --only safety --timeout 200
    echo "VCAN-STAGE2: direct vcan test exited $? at $(uptime_s) s"
else
    "$PYTHON" "$CHECKOUT/tools/vcan_guest/runner.py" --mode "$MODE" --results /vcan_results \
        --checkout "$CHECKOUT" --python "$PYTHON"
    echo "VCAN-STAGE2: runner exited $? at $(uptime_s) s"
fi
off
