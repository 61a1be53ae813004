"""What every check shares: running the learner's function, comparing what it returns with
the library's, naming the mistake, and printing the result without a traceback."""
from __future__ import annotations

import ast
import contextlib
import functools
import inspect
import math
import random
import textwrap
import types

import numpy as np
import torch

SEED = 1


class CheckFailed(AssertionError):
    """An exercise function disagreed with the library; the problems were printed above."""

    def _render_traceback_(self) -> list[str]:
        """IPython/Jupyter show this instead of a traceback through the harness: one line."""
        return [f"\x1b[1;31m{type(self).__name__}\x1b[0m: {self}"]


class Checker:
    """The cases of one check: `call` runs the learner's function, `fail`/`ok` record a case,
    `done` prints the problems and raises CheckFailed, or prints that all cases passed."""

    def __init__(self, fn, what: str):
        self.fn, self.what = fn, what
        self.name = getattr(fn, "__name__", "your function")
        self.passed, self.failures, self.deferred, self._cases = 0, [], [], []

    def call(self, case: str, *args):
        """-> (True, result), or (False, None) after recording the exception it raised."""
        try:
            return True, self.fn(*args)
        except NotImplementedError:
            raise CheckFailed(f"{self.name} ({self.what}) is not written yet: replace its "
                              f"`raise NotImplementedError(...)` line with your code, run that "
                              f"cell, then this one again") from None
        except Exception as exc:  # noqa: BLE001 - any exception is feedback for the learner
            self.fail(case, f"raised {type(exc).__name__}: {exc}{self._where(exc)}")
            return False, None

    def unpack(self, case: str, got, names: tuple[str, ...]):
        """`got` as a tuple of len(names) values, or None after saying what came back instead:
        a learner who returns only the action where (action, log_prob) is asked reads which
        values were expected, not a `cannot unpack` error from inside the check."""
        if isinstance(got, (tuple, list)) and len(got) == len(names):
            return tuple(got)
        n = len(names)
        expected = {2: "a pair", 3: "three values"}.get(n, f"{n} values")
        came = (f"{len(got)} value(s)" if isinstance(got, (tuple, list))
                else f"one {type(got).__name__}")
        self.fail(case, f"expected {expected} ({', '.join(names)}), got {came}; "
                        f"return {', '.join(names)}")
        return None

    def _where(self, exc: BaseException) -> str:
        """' (line n of my_fn)': the learner's last line that ran before the exception."""
        code = getattr(self.fn, "__code__", None)
        if code is None:
            return ""
        last = max((line for *_, line in code.co_lines() if line is not None), default=code.co_firstlineno)
        line, tb = None, exc.__traceback__
        while tb is not None:  # the innermost frame inside the function's own lines
            f = tb.tb_frame.f_code
            if f.co_filename == code.co_filename and code.co_firstlineno <= tb.tb_lineno <= last:
                line = tb.tb_lineno - code.co_firstlineno + 1
            tb = tb.tb_next
        return f" (line {line} of {self.name})" if line else ""

    def ok(self) -> None:
        self.passed += 1

    def fail(self, case: str, message: str) -> None:
        self.failures.append(f"{case}: {message}")
        self._cases.append(case)

    def no_loops(self, advice: str) -> bool:
        """Fail, saying `advice`, if the learner's function has a Python loop."""
        loops = python_loops(self.fn)
        if loops:
            self.fail("the code", f"it uses {', '.join(loops)}: {advice}")
        else:
            self.ok()
        return not loops

    def grads_later(self, case: str, got: dict, want: dict, **kwargs) -> None:
        """Compare gradients (`compare_grads`) once every case's *values* agree: a wrong
        formula that happens to give the right value on one case (log_std = 0 hides -2 log_std)
        must be named by the case where its value differs, not called "detached" here."""
        self.deferred.append((case, got, want, kwargs))

    def done(self) -> None:
        if not self.failures:
            for case, got, want, kwargs in self.deferred:
                if compare_grads(self, case, got, want, **kwargs):
                    self.ok()
        if self.failures:
            print(f"{len(self.failures)} problem(s) with {self.name} ({self.what}):")
            for message in self.failures:
                print(textwrap.fill(message, 100, initial_indent="- ", subsequent_indent="  "))
            raise CheckFailed(f"{self.name}: {self.headline()}; {len(self.failures)} problem(s) listed above; "
                              f"fix them and run this check again")
        print(f"All checks passed: {self.name} agrees with the library on {self.passed} cases.")

    def headline(self) -> str:
        """The one line Jupyter shows: the first named mistake, else the first problem."""
        named = next((m for m in self.failures if "; it looks like " in m), None)
        text = ("it looks like " + named.split("; it looks like ", 1)[1] if named
                else self.failures[0][len(self._cases[0]) + 2:])
        return text if len(text) <= 240 else text[:239] + "\u2026"


@contextlib.contextmanager
def kernel_kept():
    """Run a check without leaving a trace in the learner's kernel: Python's, NumPy's and
    torch's global RNG states and torch's grad mode are restored afterwards, whatever the
    check (or the learner's function) drew or seeded in between."""
    py, npy, grad = random.getstate(), np.random.get_state(), torch.is_grad_enabled()
    with torch.random.fork_rng(devices=[]):
        try:
            torch.manual_seed(SEED)  # the library's modules initialise from torch's RNG
            with torch.enable_grad():
                yield
        finally:
            random.setstate(py)
            np.random.set_state(npy)
            torch.set_grad_enabled(grad)


def check(what: str):
    """Decorator: `body(chk)` holds the cases of a check of functions that compute `what`."""
    def wrap(body):
        @functools.wraps(body)
        def run(fn) -> None:
            chk = Checker(fn, what)
            with kernel_kept():
                body(chk)
            chk.done()
        return run
    return wrap


# ----------------------------------------------------------------- comparing and naming

def fmt(x, digits: int = 4) -> str:
    """A short rendering of a scalar, list or tensor for feedback messages."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().tolist()
    if isinstance(x, np.ndarray):
        x = x.tolist()
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    if isinstance(x, (list, tuple)):
        inner = ", ".join(fmt(v, digits) for v in x)
        return f"[{inner}]" if isinstance(x, list) else f"({inner})"
    return repr(x)


def fmt_pair(want: float, got: float) -> tuple[str, str]:
    """Two numbers with enough digits that they never print alike when they differ."""
    for digits in range(6, 18):
        a, b = f"{want:.{digits}g}", f"{got:.{digits}g}"
        if a != b:
            return a, b
    return f"{want!r}", f"{got!r}"


def shape_of(x) -> str:
    """A tensor's shape, or the type of what came back instead."""
    if isinstance(x, torch.Tensor):
        return str(tuple(x.shape))
    return f"a {type(x).__name__}"


def close(a: torch.Tensor, b: torch.Tensor, atol: float, rtol: float) -> torch.Tensor:
    """Elementwise |a - b| <= atol + rtol |b|, in float64, NaN equal only to NaN."""
    a, b = a.detach().cpu().double(), b.detach().cpu().double()
    ok = (a - b).abs() <= atol + rtol * b.abs()
    return ok if bool(ok.all()) else ok | (a.isnan() & b.isnan())


def same(got, want: torch.Tensor, atol: float, rtol: float) -> bool:
    return (isinstance(got, torch.Tensor) and got.shape == want.shape
            and bool(close(got, want, atol, rtol).all()))


def looks_like(got, variants: dict, atol: float, rtol: float) -> str:
    """'; it looks like DESCRIPTION' for the first {description: value} variant of a common
    mistake that `got` equals (within the tolerance), else ''."""
    for description, value in variants.items():
        if same(got, value, atol, rtol):
            return f"; it looks like {description}"
    return ""


def compare(chk: Checker, case: str, what: str, got, want: torch.Tensor, variants: dict | None = None,
            atol: float = 1e-5, rtol: float = 1e-5, dtype_matters: bool = False) -> bool:
    """Record on `chk` how `got` differs from `want` (type, shape, dtype, the first value that
    differs and how many do, the common mistake it matches); -> True when they agree."""
    typed = isinstance(got, torch.Tensor) and got.shape == want.shape and (
        got.dtype == want.dtype if dtype_matters else want.is_floating_point() or not got.is_floating_point())
    if typed:
        ok = close(got, want, atol, rtol)
        if bool(ok.all()):
            return True
    hint = looks_like(got, variants or {}, atol, rtol)
    if not isinstance(got, torch.Tensor):
        chk.fail(case, f"{what} should be a tensor of shape {tuple(want.shape)}, got {shape_of(got)}{hint}")
        return False
    if got.shape != want.shape:
        chk.fail(case, f"{what} should have shape {tuple(want.shape)}, got {tuple(got.shape)}{hint}")
        return False
    if dtype_matters and got.dtype != want.dtype:
        chk.fail(case, f"{what} should keep dtype {want.dtype}, got {got.dtype}{hint}")
        return False
    if got.is_floating_point() and not want.is_floating_point():
        chk.fail(case, f"{what} should hold integers ({want.dtype}), got {got.dtype}{hint}")
        return False
    bad = (~ok).flatten()
    i = int(bad.nonzero()[0])
    w, g = fmt_pair(want.detach().double().flatten()[i].item(), got.detach().double().flatten()[i].item())
    at = tuple(int(v) for v in np.unravel_index(i, tuple(want.shape))) if want.dim() else ()
    where = f" at index {at} ({int(bad.sum())} of {bad.numel()} values differ)" if at else ""
    chk.fail(case, f"{what}: expected {w}{where}, got {g}{hint}")
    return False


def scalar(chk: Checker, case: str, what: str, got):
    """A 0-d view of a one-element tensor, or None after recording what came back instead."""
    if isinstance(got, torch.Tensor) and got.numel() == 1:
        return got.reshape(())
    reduce = " (a reduction is missing: take the mean over the batch)" if isinstance(got, torch.Tensor) else ""
    chk.fail(case, f"{what} should be a scalar tensor, got {shape_of(got)}{reduce}")
    return None


def gradients(out: torch.Tensor, inputs: dict, weight: torch.Tensor | None = None) -> dict:
    """{name: d(sum(weight * out))/d input} for leaf tensors, None where none flows."""
    loss = out.sum() if weight is None else (out * weight).sum()
    names = [n for n, x in inputs.items() if x.requires_grad]
    if not loss.requires_grad:
        return dict.fromkeys(inputs)
    grads = torch.autograd.grad(loss, [inputs[n] for n in names], allow_unused=True)
    return {**dict.fromkeys(inputs), **dict(zip(names, grads))}


def compare_grads(chk: Checker, case: str, got: dict, want: dict, hints: dict | None = None,
                  atol: float = 1e-5, rtol: float = 1e-4, floor: float = 1e-7) -> bool:
    """Compare the gradients that reached each input with the library's, elementwise within
    atol x (the largest library gradient) + rtol x |library gradient|, and never tighter than
    `floor`. `hints` maps (name, 'none' | 'leak' | 'differs') to what that usually means."""
    hints = hints or {}
    for name, w in want.items():
        g = got.get(name)
        g_zero = g is None or not bool(g.abs().sum() > 0)
        if w is None:  # no path from this input to the library's output
            if g_zero:
                continue
            chk.fail(case, f"the value is right, but gradient flows into {name}, which must get none"
                     + hints.get((name, "leak"), ""))
            return False
        g = torch.zeros_like(w) if g is None else g
        if g_zero and bool(w.abs().sum() > 0):
            chk.fail(case, f"the value is right, but no gradient reaches {name}"
                     + hints.get((name, "none"), ": something on its path is detached or not a torch op"))
            return False
        if not bool(close(g, w, max(atol * w.detach().abs().max().item(), floor), rtol).all()):
            chk.fail(case, f"the value is right, but the gradient with respect to {name} differs from the "
                     f"library's" + hints.get((name, "differs"), ": part of its path is detached (e.g. "
                                                                 "a .detach() or .item() inside the formula)"))
            return False
    return True


_LOOP_NODES = {ast.For: "a for loop", ast.AsyncFor: "a for loop", ast.While: "a while loop",
               ast.ListComp: "a list comprehension", ast.GeneratorExp: "a generator expression",
               ast.SetComp: "a set comprehension", ast.DictComp: "a dict comprehension"}
# Calls that run a Python function once per element: a loop without the word `for`.
_LOOP_CALLS = {"map": "map(...)", "filter": "filter(...)", "reduce": "functools.reduce(...)",
               "starmap": "itertools.starmap(...)", "accumulate": "itertools.accumulate(...)",
               "vectorize": "np.vectorize(...)", "frompyfunc": "np.frompyfunc(...)",
               "apply_along_axis": "np.apply_along_axis(...)", "apply_": "Tensor.apply_(...)",
               "map_": "Tensor.map_(...)"}


def python_loops(fn, _seen: set | None = None) -> list[str]:
    """Descriptions of the Python loops in `fn`, read from its syntax tree (not its text): for
    and while loops, comprehensions, per-element calls such as map(lambda ...) or
    functools.reduce, a call of itself, and the same inside the helper functions of the
    learner's own module that it calls."""
    seen = set() if _seen is None else _seen
    fn = inspect.unwrap(fn) if callable(fn) else fn
    if not isinstance(fn, types.FunctionType) or fn.__code__ in seen:
        return []
    seen.add(fn.__code__)
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(fn)))
    except (OSError, TypeError, SyntaxError):
        return []
    top = tree.body[0] if tree.body and isinstance(tree.body[0], (ast.FunctionDef, ast.Lambda)) else None
    where = f"of {fn.__name__}" if _seen is not None else "of the function"
    found, names = [], set()
    for node in ast.walk(tree):
        for kind, label in _LOOP_NODES.items():
            if isinstance(node, kind):
                found.append(f"{label} (line {node.lineno} {where})")
        if isinstance(node, ast.Call):
            callee = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", None)
            if callee in _LOOP_CALLS:
                found.append(f"{_LOOP_CALLS[callee]}, which calls a Python function once per element "
                             f"(line {node.lineno} {where})")
            elif top is not None and callee == getattr(top, "name", None) and isinstance(node.func, ast.Name):
                found.append(f"a recursive call of {callee} (line {node.lineno} {where})")
        if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Load):
            names.add(node.id)
    scope = {**fn.__globals__, **inspect.getclosurevars(fn).nonlocals}
    for name in sorted(names):
        helper = scope.get(name)
        if (isinstance(helper, types.FunctionType) and helper is not fn
                and helper.__module__ == fn.__module__):  # the learner's own helpers, not a library's
            found += python_loops(helper, seen)
    return found


def chi2_z(observed: torch.Tensor, expected: torch.Tensor) -> float:
    """Pearson's chi-square of `observed` counts against `expected`, as a standard normal z
    (Wilson-Hilferty): about N(0, 1) for a uniform draw; z > 5 happens once in ~3 million."""
    observed, expected = observed.double().flatten(), expected.double().flatten()
    return chi2_as_z(((observed - expected) ** 2 / expected).sum().item(), observed.numel() - 1)


def chi2_as_z(stat: float, dof: int) -> float:
    """A chi-square statistic with `dof` degrees of freedom as a standard normal z."""
    return ((stat / dof) ** (1 / 3) - (1 - 2 / (9 * dof))) / math.sqrt(2 / (9 * dof))


def uniform_problem(values: torch.Tensor, n: int, what: str) -> str:
    """'' when the integer `values` look uniform on 0..n-1, else what is wrong with them."""
    if values.min() < 0 or values.max() >= n:
        return f"{what} should lie in 0..{n - 1}, got {int(values.min())}..{int(values.max())}"
    if n == 1:
        return ""
    counts = torch.bincount(values, minlength=n)
    expect = len(values) / n
    missing = [k for k in range(n) if counts[k] == 0]
    if missing:
        return (f"{what} {missing[:5]} never drawn in {len(values)} samples (about {expect:.0f} each "
                f"expected)" + (f": randint's high end is exclusive, use randint(0, {n})"
                                if missing == [n - 1] else ""))
    z = chi2_z(counts, torch.full((n,), expect))
    if z <= 5:
        return ""
    ends = (counts[0] + counts[-1]) / 2
    hint = ""
    if n > 2 and abs(ends - expect / 2) < 0.25 * expect and counts[1:-1].double().mean() > 0.85 * expect:
        hint = (": the two end offsets come up half as often as the others, as with round() of a "
                "uniform float; draw integers with torch.randint(0, n) instead")
    return (f"{what} are not uniform on 0..{n - 1} (counts {counts.tolist()} over {len(values)} samples, "
            f"about {expect:.0f} each expected; chi-square z = {z:.0f}){hint}")


def independence_z(a: torch.Tensor, b: torch.Tensor, na: int, nb: int) -> float:
    """Chi-square z of the (a, b) contingency table against independent marginals."""
    table = torch.zeros(na, nb, dtype=torch.float64)
    table.index_put_((a.long(), b.long()), torch.ones(len(a), dtype=torch.float64), accumulate=True)
    expected = table.sum(1, keepdim=True) * table.sum(0, keepdim=True) / len(a)
    keep = expected > 0
    obs, exp = table[keep], expected[keep]
    dof = max((int((table.sum(1) > 0).sum()) - 1) * (int((table.sum(0) > 0).sum()) - 1), 1)
    return chi2_as_z(((obs - exp) ** 2 / exp).sum().item(), dof)


def generator(seed: int = SEED) -> torch.Generator:
    return torch.Generator().manual_seed(seed)

