"""Seeded fuzzing of every file format the suite reads, through the CLI (not a test module).

For each format (glb, c3d, csv, json layout / curves / mapping, model npz,
study toml) a small valid corpus file is made by the suite itself, then
mutated (byte flips, truncations, chunk insertions/deletions/duplications and
format-aware edits of values) from a seed, and each mutant is run through a
``mocaptools`` command in a child process with a memory cap
(``resource.setrlimit(RLIMIT_AS)``) and a wall-clock timeout.

A case is **refused** (exit 1 or 2, a one-line ``Error:`` message),
**accepted** (exit 0) or a failure: a **traceback**, a **hang** (killed at
the timeout), a **crash** (killed by a signal: a native crash or the memory
cap), or **outputs left** (a failed run left its output or a ``.part`` file).

Children are forked from a process that has already imported the CLI (the
imports cost seconds per process; a fork costs milliseconds), set their own
limits, and run ``mocaptools.cli.main.cli`` exactly as the console script
does. ``--spawn`` runs a fresh ``python -m`` interpreter per case instead.

Full run: ``python tests/fuzz/run.py`` (300 mutants per format, seed 0).
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np  # noqa: E402

FORMATS = ("glb", "c3d", "csv", "layout", "curves", "mapping", "model", "toml")
TRACEBACK = "Traceback (most recent call last)"


# -- running one case ------------------------------------------------------------------------------

@dataclass
class Outcome:
    """What one run of the CLI did."""

    argv: list[str]
    returncode: int | None
    output: str
    seconds: float
    max_rss_mb: float
    signal: int | None = None
    timed_out: bool = False
    left: list[str] = field(default_factory=list)
    cpu_seconds: float = 0.0

    @property
    def kind(self) -> str:
        if self.timed_out:
            return "hang"
        if self.signal is not None:
            return "crash"
        if TRACEBACK in self.output:
            return "traceback"
        if self.returncode == 0:
            return "accepted"
        if self.left:
            return "outputs left"
        if self.returncode in (1, 2) and self.output.strip():
            return "refused"
        return "bad exit"

    @property
    def failed(self) -> bool:
        return self.kind not in ("accepted", "refused")


def _vm_size_mb() -> float:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmSize:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _child(argv: list[str], cwd: Path, log: Path, mem_mb: float) -> None:
    """In the forked child: limits, redirection, then the CLI; never returns."""
    code = 70
    try:
        os.setpgid(0, 0)
        limit = int((_vm_size_mb() + mem_mb) * 2**20)
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.chdir(cwd)
        sys.stdin = open(0, closefd=False)
        sys.stdout = open(1, "w", closefd=False)
        sys.stderr = open(2, "w", closefd=False)
        from mocaptools.cli.main import cli

        try:
            cli.main(args=argv, prog_name="mocaptools", standalone_mode=True)
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        except BaseException:  # what the console script would print: the traceback
            traceback.print_exc()
            code = 1
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(code)


def run_cli(argv: list[str], cwd: Path, *, mem_mb: float = 1024, timeout: float = 30.0, spawn: bool = False,
            outputs: tuple[Path, ...] = ()) -> Outcome:
    """Run ``mocaptools ARGV`` in a child process with a memory cap and a timeout.

    ``outputs`` are paths (files or folders) that must not exist after a failed run;
    ``.part`` files anywhere under ``cwd`` count as left over too.
    """
    cwd = Path(cwd)
    log = cwd / ".fuzz-output.txt"
    t0 = time.perf_counter()
    if spawn:
        def limits() -> None:
            os.setpgid(0, 0)
            resource.setrlimit(resource.RLIMIT_AS, (int(mem_mb * 2**20), int(mem_mb * 2**20)))
            resource.setrlimit(resource.RLIMIT_CORE, (0, 0))

        with open(log, "wb") as fh:
            proc = subprocess.Popen([sys.executable, "-c", "from mocaptools.cli.main import main; main()", *argv],
                                    cwd=cwd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    preexec_fn=limits)
        pid = proc.pid
    else:
        pid = os.fork()
        if pid == 0:
            _child(argv, cwd, log, mem_mb)
    status, usage, timed_out = None, None, False
    while True:
        done, st, ru = os.wait4(pid, os.WNOHANG)
        if done:
            status, usage = st, ru
            break
        if time.perf_counter() - t0 > timeout:
            timed_out = True
            with _suppress():
                os.killpg(pid, signal.SIGKILL)
            _, status, usage = os.wait4(pid, 0)
            break
        time.sleep(0.005)
    seconds = time.perf_counter() - t0
    with _suppress():
        os.killpg(pid, signal.SIGKILL)  # anything the case left running in its process group
    output = log.read_text(errors="replace") if log.exists() else ""
    log.unlink(missing_ok=True)
    sig = os.WTERMSIG(status) if os.WIFSIGNALED(status) and not timed_out else None
    rc = os.WEXITSTATUS(status) if os.WIFEXITED(status) else None
    out = Outcome(argv, rc, output, seconds, usage.ru_maxrss / 1024, sig, timed_out,
                  cpu_seconds=usage.ru_utime + usage.ru_stime)
    if rc != 0:  # a failed run leaves nothing: no output (inside an output folder either) and no temporary file
        left = [p for o in outputs for p in ([o] if o.is_file() else o.rglob("*") if o.is_dir() else [])]
        out.left = [str(p) for p in left] + [str(p) for p in cwd.rglob("*.part")]
    return out


class _suppress:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc) -> bool:
        return exc[0] is not None and issubclass(exc[0], (ProcessLookupError, PermissionError, OSError))


# -- the corpus ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Target:
    """A format: its corpus file, file suffix, and the command lines that read a mutant."""

    name: str
    suffix: str
    commands: tuple[Callable[[Path, Path, Path], list[str]], ...]  # (mutant, corpus folder, case folder) -> argv


def _out(case: Path, name: str) -> str:
    return str(case / "out" / name)


TARGETS: dict[str, Target] = {
    "glb": Target("glb", ".glb", (
        lambda f, c, d: ["rig", "info", str(f)],
        lambda f, c, d: ["curves", "convert", str(f), _out(d, "o.json")],
    )),
    "c3d": Target("c3d", ".c3d", (
        lambda f, c, d: ["predict", str(f), "--model", str(c / "model.npz"), "-o", _out(d, "o.json"), "--missing", "neutral"],
        lambda f, c, d: ["solve", str(f), "--model", str(c / "model.npz"), "--rig", str(c / "rig.glb"),
                         "-o", _out(d, "o.json")],
    )),
    "csv": Target("csv", ".csv", (lambda f, c, d: ["curves", "convert", str(f), _out(d, "o.json")],)),
    "layout": Target("layout", ".json", (
        lambda f, c, d: ["capture", "simulate", str(c / "rig.glb"), str(f), str(c / "short.json"),
                         "-o", _out(d, "o.c3d")],
    )),
    "curves": Target("curves", ".json", (lambda f, c, d: ["curves", "convert", str(f), _out(d, "o.csv")],)),
    "mapping": Target("mapping", ".json", (
        lambda f, c, d: ["curves", "convert", str(c / "short.json"), _out(d, "o.json"), "--rig", str(c / "rig.glb"),
                         "--mapping", str(f)],
    )),
    "model": Target("model", ".npz", (
        lambda f, c, d: ["predict", str(c / "take.c3d"), "--model", str(f), "-o", _out(d, "o.json"), "--missing", "neutral"],
    )),
    "toml": Target("toml", ".toml", (lambda f, c, d: ["study", str(f), "-o", _out(d, "study"), "--check"],)),
}

STUDY = """[study]
name = "fuzz"
actors = ["sample:0"]
takes = ["performance:1"]
take_seconds = 2.0
seeds = [0]
sample_vertices = 800

[rom]
seconds = 30.0
fps = 30.0
seed = 0

[layouts]
methods = ["greedy"]
n_markers = [8]

[solvers]
names = ["lsq"]

[[noise]]
name = "jitter"
sigma_mm = 0.5
"""


def make_corpus(folder: Path) -> dict[str, Path]:
    """Valid files of every format, made by the suite (same bytes for the same code)."""
    from mocaptools import io, synth
    from mocaptools.simulate import simulate
    from mocaptools.io.c3d import write_markers
    from mocaptools.layout.core import vertex_markers
    from mocaptools.sample import make_sample_rig
    from mocaptools.solve.model import save_model, train_model

    folder.mkdir(parents=True, exist_ok=True)
    rig = make_sample_rig(seed=0, n_vertices_hint=800)
    io.write_rig(rig, folder / "rig.glb")
    rom = synth.rom(rig.shape_names, seconds=30, fps=30, seed=0)
    io.write_curves(rom, folder / "rom.json")
    short = synth.performance(rig.shape_names, seconds=2, fps=30, seed=1)
    io.write_curves(short, folder / "short.json")
    io.write_curves(short, folder / "short.csv")
    io.write_curves(short, folder / "curves.glb", rig=rig)
    layout = vertex_markers(rig, np.linspace(0, rig.n_vertices - 1, 10).astype(int))
    layout.save(folder / "layout.json")
    save_model(train_model(rig, layout, rom, solver="lsq", seed=0), folder / "model.npz")
    take, _ = simulate(rig, layout, short, rate=60.0, seed=0)
    write_markers(take, folder / "take.c3d")
    mapping = {n: [n] for n in rig.shape_names[:5]}
    (folder / "mapping.json").write_text(json.dumps(mapping, indent=1) + "\n")
    (folder / "study.toml").write_text(STUDY)
    return {"glb": folder / "rig.glb", "glb-curves": folder / "curves.glb", "c3d": folder / "take.c3d",
            "csv": folder / "short.csv", "layout": folder / "layout.json", "curves": folder / "short.json",
            "mapping": folder / "mapping.json", "model": folder / "model.npz", "toml": folder / "study.toml"}


# -- mutations -------------------------------------------------------------------------------------

_INTERESTING = [0, -1, 1, 2**31 - 1, 2**32, 2**63, -(2**63), 10**9, 3 * 10**8, 65535, 1e309, -1e309, 1e-320,
                float("nan"), "", "x", "\u00e9\u0000", None, True, [], {}, [[[]]], "../../etc/passwd", "/dev/zero",
                "data:application/octet-stream;base64,AAAA"]


def _bytes_mutation(data: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(data)
    if not b:
        return bytes(rng.integers(0, 256, 16, dtype=np.uint8))
    op = int(rng.integers(0, 6))
    n = len(b)
    if op == 0:  # flip a few bytes
        for i in rng.integers(0, n, int(rng.integers(1, 17))):
            b[int(i)] = int(rng.integers(0, 256))
    elif op == 1:  # truncate
        del b[int(rng.integers(0, n)):]
    elif op == 2:  # insert random bytes
        i = int(rng.integers(0, n + 1))
        b[i:i] = bytes(rng.integers(0, 256, int(rng.integers(1, 256)), dtype=np.uint8))
    elif op == 3:  # delete a chunk
        i = int(rng.integers(0, n))
        del b[i : i + int(rng.integers(1, 1024))]
    elif op == 4:  # duplicate a chunk
        i = int(rng.integers(0, n))
        chunk = b[i : i + int(rng.integers(1, 4096))]
        j = int(rng.integers(0, n + 1))
        b[j:j] = chunk * int(rng.integers(1, 4))
    else:  # overwrite a 4-byte word with an interesting integer (counts, offsets, lengths)
        i = int(rng.integers(0, max(1, n - 4)))
        v = int(rng.choice([0, 1, 0x7FFFFFFF, 0xFFFFFFFF, 0x80000000, 0xFFFF, 0x10000, 3 * 10**8 & 0xFFFFFFFF]))
        b[i : i + 4] = v.to_bytes(4, "little")
    return bytes(b)


def _mutate_value(doc, rng: np.random.Generator, depth: int = 0):
    """Replace, delete or deepen one value somewhere in a JSON-like document."""
    if isinstance(doc, dict) and doc and depth < 12 and rng.random() < 0.8:
        key = list(doc)[int(rng.integers(0, len(doc)))]
        r = rng.random()
        if r < 0.1:
            del doc[key]
        else:
            doc[key] = _mutate_value(doc[key], rng, depth + 1)
        return doc
    if isinstance(doc, list) and doc and depth < 12 and rng.random() < 0.8:
        i = int(rng.integers(0, len(doc)))
        r = rng.random()
        if r < 0.1:
            del doc[i]
        elif r < 0.15:
            doc.extend(doc[:1] * int(rng.integers(1, 4)))
        else:
            doc[i] = _mutate_value(doc[i], rng, depth + 1)
        return doc
    r = rng.random()
    if r < 0.05:
        return _Deep(int(rng.choice([200, 10_000, 100_000])))
    return _INTERESTING[int(rng.integers(0, len(_INTERESTING)))]


class _Deep:
    """A placeholder for a nesting too deep to build as Python objects; written as raw text."""

    def __init__(self, depth: int) -> None:
        self.depth = depth


def _dumps(doc) -> str:
    marks: list[int] = []

    def default(o):
        if isinstance(o, _Deep):
            marks.append(o.depth)
            return f"@@DEEP{len(marks) - 1}@@"
        raise TypeError

    text = json.dumps(doc, default=default)
    for i, d in enumerate(marks):
        text = text.replace(f'"@@DEEP{i}@@"', "[" * d + "]" * d)
    return text


def _json_mutation(data: bytes, rng: np.random.Generator) -> bytes:
    doc = json.loads(data)
    for _ in range(int(rng.integers(1, 4))):
        doc = _mutate_value(doc, rng)
    return _dumps(doc).encode()


def _glb_mutation(data: bytes, rng: np.random.Generator) -> bytes:
    """Edit the JSON chunk of a GLB and rebuild a valid container around it."""
    import struct

    jlen = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20 : 20 + jlen])
    rest = data[20 + jlen :]
    blob = rest[8:] if len(rest) >= 8 else b""
    if rng.random() < 0.3 and doc.get("buffers"):  # an external buffer: outside paths, devices, data URIs
        doc["buffers"][0]["uri"] = str(rng.choice(["/etc/passwd", "../../proc/self/cmdline", "/dev/zero",
                                                    "fifo", "missing.bin", "data:,abc", "..%2f..%2fetc%2fpasswd"]))
    for _ in range(int(rng.integers(1, 4))):
        doc = _mutate_value(doc, rng)
    text = _dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    blob += b"\0" * (-len(blob) % 4)
    return (struct.pack("<4sII", b"glTF", 2, 28 + len(text) + len(blob)) + struct.pack("<II", len(text), 0x4E4F534A)
            + text + struct.pack("<II", len(blob), 0x004E4942) + blob)


def _npz_mutation(data: bytes, rng: np.random.Generator) -> bytes:
    """Change one array of a model (shape, dtype, values) or its header, re-saved as a valid archive."""
    import io as _io

    with np.load(_io.BytesIO(data)) as z:
        arrays = {k: z[k] for k in z.files}
    key = list(arrays)[int(rng.integers(0, len(arrays)))]
    a = arrays[key]
    op = int(rng.integers(0, 7))
    if key == "header" and op < 4:
        header = json.loads(a.tobytes())
        header = _mutate_value(header, rng)
        arrays[key] = np.frombuffer(_dumps(header).encode(), dtype=np.uint8)
    elif op == 0:
        arrays[key] = a.ravel()[: max(0, a.size - int(rng.integers(1, 4)))]
    elif op == 1:
        arrays[key] = a.T if a.ndim == 2 else a.reshape(-1, 1)
    elif op == 2:
        arrays[key] = a.astype(str(rng.choice(["<U3", "<i8", "?", "<f4", "<c16"])))
    elif op == 3:
        b = np.array(a, dtype=np.float64).ravel()
        if b.size:
            b[int(rng.integers(0, b.size))] = float(rng.choice([np.nan, np.inf, 1e308, -1e308]))
        arrays[key] = b.reshape(a.shape)
    elif op == 4:
        arrays[key] = np.zeros((0,) + a.shape[1:])
    elif op == 5:
        del arrays[key]
    else:
        arrays[key] = np.concatenate([a, a]) if a.ndim else a
    buf = _io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


_TOML_VALUES = ["0", "-1", "1e309", "inf", "nan", "65535", "4294967296", "99999999999999999999", '"x"', "[]",
                "[" * 5000 + "]" * 5000, "{}", "true", '"sample:-1"', '"performance:x"', '"../../etc/passwd"',
                '"/dev/zero"', "[0, 0]", "3000000", '"\\u0000"']


def _toml_mutation(data: bytes, rng: np.random.Generator) -> bytes:
    lines = data.decode().splitlines()
    for _ in range(int(rng.integers(1, 3))):
        i = int(rng.integers(0, len(lines)))
        r = rng.random()
        if r < 0.15:
            del lines[i]
        elif r < 0.25:
            lines.insert(i, lines[int(rng.integers(0, len(lines)))])
        elif "=" in lines[i]:
            key = lines[i].split("=", 1)[0]
            lines[i] = f"{key}= {_TOML_VALUES[int(rng.integers(0, len(_TOML_VALUES)))]}"
    return ("\n".join(lines) + "\n").encode()


STRUCTURED: dict[str, Callable[[bytes, np.random.Generator], bytes]] = {
    "glb": _glb_mutation, "layout": _json_mutation, "curves": _json_mutation, "mapping": _json_mutation,
    "model": _npz_mutation, "toml": _toml_mutation,
}


def mutate(fmt: str, data: bytes, rng: np.random.Generator) -> bytes:
    """One seeded mutant: format-aware edits for about half the cases, byte-level ones (incl. truncation) otherwise."""
    structured = STRUCTURED.get(fmt)
    if structured is not None and rng.random() < 0.5:
        try:
            return structured(data, rng)
        except (ValueError, KeyError, TypeError, IndexError, UnicodeDecodeError):
            pass
    if fmt == "c3d" and rng.random() < 0.6:  # most of a C3D's decisions are in its header and parameters
        head = min(len(data), 512 * 12)
        return _bytes_mutation(data[:head], rng) + data[head:]
    return _bytes_mutation(data, rng)


# -- a run -----------------------------------------------------------------------------------------

@dataclass
class Report:
    """Outcome counts per format, and the failing cases."""

    counts: dict[str, Counter] = field(default_factory=dict)
    failures: list[tuple[str, int, Outcome]] = field(default_factory=list)
    worst_seconds: dict[str, float] = field(default_factory=dict)
    worst_rss_mb: dict[str, float] = field(default_factory=dict)

    @property
    def n_failed(self) -> int:
        return len(self.failures)

    def table(self) -> str:
        kinds = ("refused", "accepted", "traceback", "hang", "crash", "outputs left", "bad exit")
        head = f"{'format':<9}{'cases':>6}" + "".join(f"{k:>14}" for k in kinds) + f"{'max s':>8}{'max RSS MB':>12}"
        rows = [head]
        for fmt, c in self.counts.items():
            rows.append(f"{fmt:<9}{sum(c.values()):>6}" + "".join(f"{c.get(k, 0):>14}" for k in kinds)
                        + f"{self.worst_seconds.get(fmt, 0):>8.2f}{self.worst_rss_mb.get(fmt, 0):>12.0f}")
        return "\n".join(rows)


def fuzz(work: Path, *, formats: tuple[str, ...] = FORMATS, n: int = 300, seed: int = 0, mem_mb: float = 1024,
         timeout: float = 30.0, spawn: bool = False, log: Callable[[str], None] | None = None) -> Report:
    """Run ``n`` seeded mutants of each format through the CLI in ``work`` (made empty first)."""
    if work.exists():
        shutil.rmtree(work)
    corpus = make_corpus(work / "corpus")
    os.mkfifo(work / "corpus" / "fifo")
    report = Report()
    for fmt in formats:
        target = TARGETS[fmt]
        for k, command in enumerate(target.commands):  # the unmutated file must go through, or the run proves nothing
            case = work / "cases" / f"{fmt}-baseline-{k}"
            (case / "out").mkdir(parents=True)
            original = case / f"fuzz{target.suffix}"
            shutil.copy(corpus["glb-curves"] if fmt == "glb" and k % 2 else corpus[fmt], original)
            out = run_cli(command(original, corpus["glb"].parent, case), case, mem_mb=mem_mb, timeout=timeout,
                          spawn=spawn)
            if out.kind != "accepted":
                raise RuntimeError(f"{fmt}: the unmutated corpus file is not accepted by "
                                   f"{' '.join(out.argv)}:\n{out.output[-2000:]}")
            shutil.rmtree(case)
        counts: Counter = Counter()
        for i in range(n):
            rng = np.random.default_rng([seed, FORMATS.index(fmt), i])  # the same mutants whichever formats run
            source = corpus["glb-curves"] if fmt == "glb" and i % 2 else corpus[fmt]
            case = work / "cases" / f"{fmt}-{i}"
            case.mkdir(parents=True)
            (case / "out").mkdir()
            (case / "fifo").exists() or os.mkfifo(case / "fifo")
            mutant = case / f"fuzz{target.suffix}"
            mutant.write_bytes(mutate(fmt, source.read_bytes(), rng))
            argv = target.commands[i % len(target.commands)](mutant, corpus["glb"].parent, case)
            out = run_cli(argv, case, mem_mb=mem_mb, timeout=timeout, spawn=spawn, outputs=(case / "out",))
            counts[out.kind] += 1
            report.worst_seconds[fmt] = max(report.worst_seconds.get(fmt, 0.0), out.seconds)
            report.worst_rss_mb[fmt] = max(report.worst_rss_mb.get(fmt, 0.0), out.max_rss_mb)
            if out.failed:
                report.failures.append((fmt, i, out))
                keep = work / "failures" / f"{fmt}-{i}{target.suffix}"
                keep.parent.mkdir(exist_ok=True)
                shutil.copy(mutant, keep)
                if log:
                    log(f"{fmt} #{i}: {out.kind}: {' '.join(argv)}\n{out.output[-1500:]}")
            shutil.rmtree(case)
        report.counts[fmt] = counts
        if log:
            log(f"{fmt}: {dict(counts)}")
    return report


__all__ = ["FORMATS", "Outcome", "Report", "TARGETS", "fuzz", "make_corpus", "mutate", "run_cli"]
