"""host_memory.retain_freed_memory: after it, freeing and reallocating a block larger than
glibc's mmap threshold reuses the faulted-in pages (measured in a fresh process)."""

import subprocess
import sys
import textwrap

import pytest

PROBE = textwrap.dedent("""
    import ctypes, resource, sys
    from graspformer_jax.host_memory import retain_freed_memory
    ok = retain_freed_memory() if sys.argv[1] == "retain" else True
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = (ctypes.c_void_p,)
    size = 256 * 2**20
    faults = []
    for _ in range(3):
        block = libc.malloc(size)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        ctypes.memset(block, 1, size)  # touch every page
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
        libc.free(block)
    print(ok, faults[1], faults[2])
""")


def _faults(mode: str) -> tuple[bool, int, int]:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True,
                         check=True).stdout.split()
    return out[0] == "True", int(out[1]), int(out[2])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc only")
def test_freed_memory_is_reused_without_page_faults():
    _, *default = _faults("default")  # 256 MiB mapped afresh each time: every page faults again
    ok, *retained = _faults("retain")  # the heap keeps the pages: touching them again is free
    assert ok and max(retained) < max(100, min(default) // 10), (default, retained)
