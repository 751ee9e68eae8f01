#!/usr/bin/env bash
# Interoperability of po4ao.rtc.dao with daoBase's own C library (Durham-Adaptive-Optics/daoBase).
#
#   DAOBASE=/path/to/daoBase scripts/dao_interop.sh [REV ...]
#
# DAOBASE: a daoBase checkout (work tree) or its git directory; REV: revisions to test when DAOBASE
# is a git repository (default: HEAD; e.g. "HEAD 079a327c" tests the FIFO layout and the one before).
# For each revision it builds libdao.so from src/c/dao.c alone (an empty gsl/gsl_blas.h stands in
# for GSL, which dao.c includes but does not call), compiles a small C program against that
# revision's dao.h, and checks:
#   1. offsetof()/sizeof() of IMAGE_METADATA and IMAGE_KEYWORD == po4ao.rtc.dao's tables;
#   2. lockstep, both directions: the C program writes frame k (float32 12x7, daoShmImage2Shm) to
#      stream A, po4ao reads it (FrameReader, semaphore 9) and answers on stream B (float64, 33
#      values, created by po4ao) which the C program waits for (daoShmWaitForSemaphoreTimeout,
#      semaphore 0) and reads (daoShmShm2Img's mapping); every frame compared bit for bit with a
#      hash pattern, cnt0 == k on both sides;
#   3. free running: the C program writes frames without waiting; po4ao reads the newest each time:
#      cnt0 increasing, every frame bit-exact, frames + dropped == frames written.
# Exit status 0 when everything matches.  N_LOCK, N_FREE, FIFO_DEPTH (a FIFO revision's depth of
# stream A, default "1 4") tune it.
set -euo pipefail

here="$(cd "$(dirname "$0")/.." && pwd)"
PYTHON="${PYTHON:-$here/.venv/bin/python}"
N_LOCK="${N_LOCK:-2000}"
N_FREE="${N_FREE:-5000}"
FIFO_DEPTHS="${FIFO_DEPTH:-1 4}"
: "${DAOBASE:?set DAOBASE to a daoBase checkout or git directory}"
revs=("$@")
[ ${#revs[@]} -eq 0 ] && revs=(HEAD)

work="$(mktemp -d /tmp/dao_interop.XXXXXX)"
trap 'rm -rf "$work"; rm -f /dev/shm/sem.po4aoA_sem?? /dev/shm/sem.po4aoA_semlog' EXIT
mkdir -p "$work/stub/gsl" && : > "$work/stub/gsl/gsl_blas.h"

cat > "$work/helper.c" <<'EOF'
/* po4ao's DAO interoperability helper: daoBase's C library on the other side of the streams. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <stddef.h>
#include <time.h>
#include <unistd.h>
#include "dao.h"

static uint32_t h32(uint64_t k, uint64_t i) {
    uint32_t h = (uint32_t)(k * 0x9E3779B1u) ^ (uint32_t)(i * 0x85EBCA77u);
    h ^= h >> 15; h *= 0x2C1B3C6Du; h ^= h >> 12; h *= 0x297A2D39u; h ^= h >> 15;
    return h;
}
static void pat32(float *o, size_t n, uint64_t k) {      /* finite floats: exponent's top bit cleared */
    for (size_t i = 0; i < n; i++) { uint32_t b = h32(k, i) & 0xBFFFFFFFu; memcpy(&o[i], &b, 4); }
}
static void pat64(double *o, size_t n, uint64_t k) {
    for (size_t i = 0; i < n; i++) {
        uint64_t b = (((uint64_t)h32(k, 2 * i) << 32) | h32(k, 2 * i + 1)) & 0xBFFFFFFFFFFFFFFFull;
        memcpy(&o[i], &b, 8);
    }
}
#define OFF(s, f) printf("%s.%s %zu\n", #s, #f, offsetof(s, f))
static void line(char *buf) { if (!fgets(buf, 64, stdin)) exit(3); }

int main(int argc, char **argv) {
    if (argc > 1 && !strcmp(argv[1], "offsets")) {
        OFF(IMAGE_METADATA, name); OFF(IMAGE_METADATA, naxis); OFF(IMAGE_METADATA, size);
        OFF(IMAGE_METADATA, nelement); OFF(IMAGE_METADATA, atype); OFF(IMAGE_METADATA, creation_time);
        OFF(IMAGE_METADATA, last_access); OFF(IMAGE_METADATA, atime); OFF(IMAGE_METADATA, shared);
        OFF(IMAGE_METADATA, status); OFF(IMAGE_METADATA, logflag); OFF(IMAGE_METADATA, sem);
        OFF(IMAGE_METADATA, cnt0); OFF(IMAGE_METADATA, cnt1); OFF(IMAGE_METADATA, cnt2);
        OFF(IMAGE_METADATA, write); OFF(IMAGE_METADATA, NBkw); OFF(IMAGE_METADATA, lastPos);
        OFF(IMAGE_METADATA, lastNb); OFF(IMAGE_METADATA, packetNb); OFF(IMAGE_METADATA, packetTotal);
        OFF(IMAGE_METADATA, lastNbArray);
#ifdef DAO_FIFO
        OFF(IMAGE_METADATA, fifo_size); OFF(IMAGE_METADATA, fifo_last_written);
#endif
        OFF(IMAGE_KEYWORD, name); OFF(IMAGE_KEYWORD, type); OFF(IMAGE_KEYWORD, value); OFF(IMAGE_KEYWORD, comment);
        printf("sizeof.IMAGE_METADATA %zu\nsizeof.IMAGE_KEYWORD %zu\n", sizeof(IMAGE_METADATA), sizeof(IMAGE_KEYWORD));
        return 0;
    }
    if (argc < 7) { fprintf(stderr, "usage: helper offsets | helper run A B n_lock n_free depth\n"); return 2; }
    const char *pa = argv[2], *pb = argv[3];
    long n_lock = atol(argv[4]), n_free = atol(argv[5]), depth = atol(argv[6]);
    char buf[64];
    IMAGE *a = calloc(1, sizeof(IMAGE)), *b = calloc(1, sizeof(IMAGE));
    uint32_t size[2] = {12, 7};
#ifdef DAO_FIFO
    if (daoShmImageCreate_FIFO(a, pa, 2, size, _DATATYPE_FLOAT, 1, 0, (uint32_t)depth) != 0) return 4;
#else
    (void)depth;
    if (daoShmImageCreate(a, pa, 2, size, _DATATYPE_FLOAT, 1, 0) != 0) return 4;
#endif
    printf("ready\n"); fflush(stdout);
    line(buf);                                            /* po4ao opened A and created B */
    if (daoShmShm2Img(pb, b) != 0) return 5;
    if (b->md[0].atype != _DATATYPE_DOUBLE || b->md[0].nelement != 33 || b->md[0].size[0] != 33
        || b->md[0].size[1] != 1 || b->md[0].sem != 10) { fprintf(stderr, "B header\n"); return 6; }
    float fa[84]; double want[33];
    long ok = 0, bad = 0, badcnt = 0, tmo = 0;
    for (long k = 1; k <= n_lock; k++) {
        pat32(fa, 84, (uint64_t)k);
        daoShmImage2Shm(fa, 84, a);
        struct timespec ts; clock_gettime(CLOCK_REALTIME, &ts); ts.tv_sec += 5;
        if (daoShmWaitForSemaphoreTimeout(b, 0, &ts) != DAO_SUCCESS) { tmo++; break; }
        double *got;
#ifdef DAO_FIFO
        void *seg; uint32_t idx; uint64_t c;
        daoShmGetNewestSegment(b, &seg, &idx, &c);
        got = (double *)seg;
#else
        got = b->array.D;
        uint64_t c = b->md[0].cnt0;
#endif
        pat64(want, 33, (uint64_t)k + 1000003u);
        if (memcmp(got, want, sizeof want)) bad++; else ok++;
        if (c != (uint64_t)k || daoShmGetCounter(b) != (uint64_t)k) badcnt++;
    }
    printf("lock %ld %ld %ld %ld\n", ok, bad, badcnt, tmo); fflush(stdout);
    line(buf);                                            /* free running */
    for (long k = n_lock + 1; k <= n_lock + n_free; k++) {
        pat32(fa, 84, (uint64_t)k);
        daoShmImage2Shm(fa, 84, a);
        if (k % 8 == 0) usleep(300);
    }
    printf("free %lu\n", (unsigned long)daoShmGetCounter(a)); fflush(stdout);
    line(buf);                                            /* end */
    daoShmCloseShm(b);
    daoShmCloseShm(a);
    unlink(pa);
    return 0;
}
EOF

cat > "$work/side.py" <<'EOF'
"""po4ao's side: offsets, then lockstep and free-running frames against the C helper."""
import json, subprocess, sys, numpy as np
from po4ao.rtc import dao
from po4ao.rtc.stream import FrameReader

helper, shm, n_lock, n_free, depth, fifo = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), \
    int(sys.argv[5]), sys.argv[6] == "1"
out = {"fifo_library": fifo, "depth": depth}

got = dict(l.split() for l in subprocess.run([helper, "offsets"], capture_output=True, text=True,
                                             check=True).stdout.splitlines())
ours = {f"IMAGE_METADATA.{k}": o for k, (o, _) in dao.MD_FIELDS.items()}
if fifo:
    ours.update({f"IMAGE_METADATA.{k}": o for k, (o, _) in dao.FIFO_FIELDS.items()})
ours.update({f"IMAGE_KEYWORD.{k}": o for k, (o, _) in dao.KW_FIELDS.items()})
ours["sizeof.IMAGE_METADATA"] = dao.MD_SIZE if fifo else dao.MD_SIZE_CLASSIC
ours["sizeof.IMAGE_KEYWORD"] = dao.KW_SIZE
diff = {k: (int(v), ours.get(k)) for k, v in got.items() if ours.get(k) != int(v)}
out["offsets_checked"], out["offsets_differ"] = len(got), diff


def h32(k, i):
    M = 0xFFFFFFFF
    h = ((k * 0x9E3779B1) & M) ^ ((i * 0x85EBCA77) & M)
    h ^= h >> 15; h = (h * 0x2C1B3C6D) & M; h ^= h >> 12; h = (h * 0x297A2D39) & M; h ^= h >> 15
    return h


def pat32(k, n):
    i = np.arange(n, dtype=np.uint64)
    return (h32(np.uint64(k), i) & np.uint64(0xBFFFFFFF)).astype(np.uint32).view(np.float32)


def pat64(k, n):
    i = np.arange(n, dtype=np.uint64)
    b = (h32(np.uint64(k), 2 * i) << np.uint64(32)) | h32(np.uint64(k), 2 * i + np.uint64(1))
    return (b & np.uint64(0xBFFFFFFFFFFFFFFF)).view(np.float64)


pa, pb = f"{shm}/po4aoA.im.shm", f"{shm}/po4aoB.im.shm"
p = subprocess.Popen([helper, "run", pa, pb, str(n_lock), str(n_free), str(depth)], stdin=subprocess.PIPE,
                     stdout=subprocess.PIPE, text=True)
try:
    assert p.stdout.readline().strip() == "ready"
    a = dao.DaoStream.open(pa, shape=(12, 7), dtype=np.float32)
    out["A"] = {"generation": a.generation, "fifo_size": a.fifo_size, "shape": list(a.shape), "sem": a.n_sem}
    b = dao.DaoStream.create("po4aoB", (33,), np.float64, shm, generation="fifo" if fifo else "classic")
    fr = FrameReader(a, semaphore=9)
    p.stdin.write("go\n"); p.stdin.flush()
    lock_bad = lock_cnt = 0
    for k in range(1, n_lock + 1):
        f = fr.next(5.0)
        lock_cnt += f.cnt0 != k
        lock_bad += f.data.tobytes() != pat32(k, 84).reshape(12, 7).tobytes()
        b.write(pat64(k + 1000003, 33))
    c_ok, c_bad, c_badcnt, c_tmo = map(int, p.stdout.readline().split()[1:])
    out["lock"] = {"frames": n_lock, "py_read_bad": lock_bad, "py_cnt0_bad": lock_cnt, "c_read_ok": c_ok,
                   "c_read_bad": c_bad, "c_cnt0_bad": c_badcnt, "c_timeouts": c_tmo, "dropped": fr.stats.dropped}
    st0 = (fr.stats.frames, fr.stats.dropped)
    p.stdin.write("free\n"); p.stdin.flush()
    prev, bad, mono = n_lock, 0, 0
    while prev < n_lock + n_free:
        f = fr.next(5.0)
        mono += f.cnt0 <= prev
        prev = f.cnt0
        bad += f.data.tobytes() != pat32(f.cnt0, 84).reshape(12, 7).tobytes()
    c_last = int(p.stdout.readline().split()[1])
    fr_n, dr_n = fr.stats.frames - st0[0], fr.stats.dropped - st0[1]
    out["free"] = {"written": n_free, "read": fr_n, "dropped": dr_n, "bad": bad, "not_increasing": mono,
                   "c_cnt0": c_last, "out_of_order": fr.stats.out_of_order}
    p.stdin.write("end\n"); p.stdin.flush()
    rc = p.wait(30)
    a.close(); b.destroy()
finally:
    if p.poll() is None:
        p.kill()
L, F = out["lock"], out["free"]
out["ok"] = bool(rc == 0 and not diff and L["py_read_bad"] == L["py_cnt0_bad"] == L["c_read_bad"] == L["c_cnt0_bad"]
                 == L["c_timeouts"] == L["dropped"] == 0 and L["c_read_ok"] == n_lock and F["bad"] == 0
                 and F["not_increasing"] == 0 and F["read"] + F["dropped"] == n_free
                 and F["c_cnt0"] == n_lock + n_free)
print(json.dumps(out))
sys.exit(0 if out["ok"] else 1)
EOF

status=0
for rev in "${revs[@]}"; do
    src="$work/src-$rev"
    mkdir -p "$src/include" "$src/src/c"
    if git -C "$DAOBASE" rev-parse --git-dir >/dev/null 2>&1; then
        git -C "$DAOBASE" show "$rev:include/dao.h" > "$src/include/dao.h"
        git -C "$DAOBASE" show "$rev:src/c/dao.c" > "$src/src/c/dao.c"
        full="$(git -C "$DAOBASE" rev-parse "$rev")"
    else
        cp "$DAOBASE/include/dao.h" "$src/include/"; cp "$DAOBASE/src/c/dao.c" "$src/src/c/"; full="work tree"
    fi
    fifo=0; grep -q "fifo_size" "$src/include/dao.h" && fifo=1
    def=""; [ $fifo = 1 ] && def="-DDAO_FIFO"
    gcc -O2 -fPIC -shared -fopenmp -I"$src/include" -I"$work/stub" "$src/src/c/dao.c" -o "$src/libdao.so" -lpthread -lm
    gcc -O2 $def -I"$src/include" -I"$work/stub" "$work/helper.c" -o "$src/helper" -L"$src" -ldao -Wl,-rpath,"$src" -lpthread
    depths="1"; [ $fifo = 1 ] && depths="$FIFO_DEPTHS"
    for depth in $depths; do
        shm="$work/shm-$rev-$depth"; mkdir -p "$shm"
        echo "== daoBase $rev ($full), $( [ $fifo = 1 ] && echo "FIFO layout, depth $depth" || echo "classic layout")"
        if ! PYTHONPATH="$here/src${PYTHONPATH:+:$PYTHONPATH}" "$PYTHON" "$work/side.py" "$src/helper" "$shm" \
                "$N_LOCK" "$N_FREE" "$depth" "$fifo"; then
            status=1
        fi
    done
done
[ $status = 0 ] && echo "dao interop: OK" || echo "dao interop: FAILED"
exit $status
