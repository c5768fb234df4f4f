"""The README's Python example runs as written and prints the numbers it claims.

Every ``print(...)  # ~[...]`` line of a README python block claims the numbers inside the
``~[...]`` groups of its comment; the test runs the block, records what each print call wrote,
and compares the numbers in order (a few per cent, the spread of XLA versions and flags).
"""
import builtins
import io
import re
from pathlib import Path

import jax
import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"
NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
RTOL, ATOL = 0.03, 1e-12


def claimed(comment: str) -> list[float] | None:
    """The numbers of the ``~[...]`` groups of a comment (brackets balanced), or None."""
    out, found, i = [], False, 0
    while (i := comment.find("~[", i)) >= 0:
        depth, j = 0, i + 1
        while j < len(comment):
            depth += {"[": 1, "]": -1}.get(comment[j], 0)
            if depth == 0:
                break
            j += 1
        out += [float(x) for x in NUMBER.findall(comment[i + 1:j + 1])]
        found, i = True, j
    return out if found else None


def claims(code: str) -> list[list[float] | None]:
    """Per print statement of the block (source order): its claimed numbers or None."""
    result = []
    for line in code.splitlines():
        if re.match(r"\s*print\(", line):
            _, _, comment = line.partition("  # ")
            result.append(claimed(comment))
    return result


def test_claim_parser():
    assert claimed("~[0.0053, 0.0044] deg") == [0.0053, 0.0044]
    assert claimed("~[[1, 2], [3e-4, -5]] and ~[6]") == [1, 2, 3e-4, -5, 6]
    assert claimed("status 0 = ok") is None


def test_readme_python_example_prints_what_it_claims():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert blocks
    old_x64 = jax.config.jax_enable_x64
    try:
        for code in blocks:
            printed = []

            def recording_print(*args, **kwargs):
                buf = io.StringIO()
                builtins.print(*args, **{**kwargs, "file": buf})
                printed.append(buf.getvalue())
                builtins.print(buf.getvalue(), end="")

            exec(compile(code, "README.md", "exec"), {"print": recording_print})
            expected = claims(code)
            assert len(printed) == len(expected), "one print call per print line (no loops in README examples)"
            for want, text in zip(expected, printed):
                if want is None:
                    continue
                got = [float(x) for x in NUMBER.findall(text)]
                assert len(got) == len(want), f"README claims {want}, the code prints {text!r}"
                np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL,
                                           err_msg=f"README claims {want}, the code prints {text!r}")
    finally:
        jax.config.update("jax_enable_x64", old_x64)
