"""jemalloc for the training processes (``training.allocator``)."""
import subprocess
import sys

import pytest

from training import allocator


def test_child_environment_preloads_jemalloc_where_found(monkeypatch):
    monkeypatch.setattr(allocator, "find_jemalloc", lambda: "/opt/lib/libjemalloc.so.2")
    env = allocator.child_environment({"PATH": "/bin"})
    assert env["LD_PRELOAD"] == "/opt/lib/libjemalloc.so.2"
    assert env["MALLOC_CONF"] == allocator.JEMALLOC_CONF
    assert env["PATH"] == "/bin"


def test_child_environment_leaves_a_preload_or_a_missing_library_alone(monkeypatch):
    monkeypatch.setattr(allocator, "find_jemalloc", lambda: "/opt/lib/libjemalloc.so.2")
    assert allocator.child_environment({"LD_PRELOAD": "/x/libtcmalloc.so"}) == {
        "LD_PRELOAD": "/x/libtcmalloc.so"}
    monkeypatch.setattr(allocator, "find_jemalloc", lambda: None)
    assert "LD_PRELOAD" not in allocator.child_environment({"PATH": "/bin"})


def test_a_process_started_with_it_runs_on_jemalloc():
    library = allocator.find_jemalloc()
    if library is None:
        pytest.skip("libjemalloc2 is not installed here")
    env = allocator.child_environment({"PATH": "/usr/bin:/bin"})
    maps = subprocess.run([sys.executable, "-c", "print(open('/proc/self/maps').read())"],
                          env=env, capture_output=True, text=True, check=True).stdout
    assert "libjemalloc" in maps
    plain = subprocess.run([sys.executable, "-c", "print(open('/proc/self/maps').read())"],
                           env={"PATH": "/usr/bin:/bin"}, capture_output=True, text=True,
                           check=True).stdout
    assert "libjemalloc" not in plain


def test_glibc_malloc_takes_the_design_settings():
    """Each ``mallopt`` call succeeds (glibc answers 0 to a parameter it rejects)."""
    assert allocator.tune_glibc_malloc()
