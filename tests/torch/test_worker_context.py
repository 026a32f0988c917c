"""Loader workers import the lyftprep their parent runs, whatever folder they start in (a source checkout with a
non-editable install: Python 3.11's forkserver puts the start folder first on its path)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import lyftprep

PROBE = textwrap.dedent(
    """
    import lyftprep
    from lyftprep.torch.workers import worker_context


    def report(q):
        import lyftprep

        q.put(lyftprep.__file__)


    if __name__ == "__main__":
        ctx = worker_context()
        q = ctx.Queue()
        p = ctx.Process(target=report, args=(q,))
        p.start()
        print(q.get(timeout=120))
        p.join()
    """
)


def test_a_worker_started_beside_another_lyftprep_tree_imports_ours(tmp_path):
    other = tmp_path / "checkout"
    (other / "lyftprep").mkdir(parents=True)
    (other / "lyftprep" / "__init__.py").write_text("")  # another tree, as a checkout's is to an installed package
    script = tmp_path / "bin" / "probe.py"
    script.parent.mkdir()
    script.write_text(PROBE)
    done = subprocess.run([sys.executable, str(script)], cwd=other, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip() == lyftprep.__file__, done.stdout
