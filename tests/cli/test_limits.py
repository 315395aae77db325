"""Issue 26: what a model or a file may ask of nanocal is bounded before any work (no hang, no unbounded
memory), each case as a user meets it (its command in the test's docstring)."""

from __future__ import annotations

import numpy as np
import pytest

from nanocal.model import Effect, default_model
from tests.helpers import RESOURCES, run_cli


def _rig_with(tmp_path, old: str, new: str, name: str = "m.toml"):
    text = (RESOURCES / "thesis_rig.toml").read_text()
    assert old in text
    (tmp_path / name).write_text(text.replace(old, new))
    return name


@pytest.mark.parametrize("args", [
    ["simulate", "--duration", "1", "--out", "o.csv", "--model", "eN.toml", "--no-report"],
    ["diagnose", "rec.csv", "--model", "eN.toml", "--no-report"],
    ["chirp-test", "--model", "eN.toml", "--f1", "100", "--rate", "100", "--out", "c.csv", "--no-report"],
], ids=["simulate", "diagnose", "chirp-test"])
def test_a_stiffness_the_rate_cannot_resolve_is_refused_before_any_kernel_runs(tmp_path, args):
    """`sed 's/errorN = 1.6/errorN = 1e14/' thesis_rig.toml > eN.toml; nanocal simulate --duration 1 --out o.csv
    --model eN.toml --no-report` ran for over 10 minutes and ignored Ctrl-C: 3.8e7 RK4 sub-steps per sample."""
    _rig_with(tmp_path, "errorN = 1.6", "errorN = 1e14", "eN.toml")
    if "rec.csv" in args:
        (tmp_path / "rec.csv").write_bytes((RESOURCES.parents[1] / "data" / "example-rig" / "prbs.csv").read_bytes())
    p = run_cli(args, tmp_path, timeout=600)  # a safety net against a hang, not a measure of speed
    assert p.returncode == 2, p.stderr
    line = p.stderr.strip().splitlines()[-1]
    assert line.startswith("error: ") and "RK4 sub-steps per sample" in line and "--model" in line, line
    assert "Traceback" not in p.stderr
    assert not (tmp_path / "o.csv").exists() and not (tmp_path / "c.csv").exists()


def test_a_long_simulation_returns_to_python_between_pieces_with_the_same_result(monkeypatch):
    """The open-loop kernel runs in pieces of at most CHUNK_STEPS sub-steps (a signal is answered between
    them), and the pieces give the one call's result bit for bit, for every kind of plant and both holds."""
    import nanocal.sim.plant as P

    base = default_model()
    models = [base, base.replace(spring="linear"), base.with_effects([Effect("coulomb_friction", {"force_N": 0.5})]),
              base.with_effects([Effect("actuator_lag", {"time_constant_s": 1e-3})]),
              base.with_effects([Effect("resonance", {"frequency_hz": 150.0, "damping_ratio": 0.02, "weight": 0.05})]),
              base.with_effects([Effect("saturation", {"limit_A": 0.3})]),
              base.with_effects([Effect("time_delay", {"delay_s": 2e-3})]),
              base.with_effects([Effect("time_delay", {"delay_s": 2.4e-3})]),  # a fractional delay
              base.with_effects([Effect("time_delay", {"delay_s": 0.3e-3}),
                                 Effect("resonance", {"frequency_hz": 150.0, "damping_ratio": 0.02, "weight": 0.05})])]
    u = 0.4 * np.sign(np.sin(np.arange(3000) * 0.013)) + 0.1 * np.random.default_rng(0).standard_normal(3000)
    calls = []
    kernel = P._open_loop_kernel

    def counted(*args):
        calls.append(args[0].size)
        return kernel(*args)

    monkeypatch.setattr(P, "_open_loop_kernel", counted)
    for m in models:
        plant = P.compile_plant(m)
        for intersample in ("zoh", "foh"):
            monkeypatch.setattr(P, "CHUNK_STEPS", 10**12)
            calls.clear()
            whole = P.propagate(plant, u, 1e-3, intersample=intersample)
            assert calls == [u.size]
            monkeypatch.setattr(P, "CHUNK_STEPS", 250)
            calls.clear()
            pieces = P.propagate(plant, u, 1e-3, intersample=intersample)
            assert len(calls) > 5, (m.effects, calls)
            for a, b in zip(whole, pieces):
                np.testing.assert_array_equal(a, b)


def _closed_loop_cases():
    import dataclasses

    base = default_model()
    res = Effect("resonance", {"frequency_hz": 150.0, "damping_ratio": 0.02, "weight": 0.05})
    return {"thesis": base, "linear": base.replace(spring="linear"),
            "friction": base.with_effects([Effect("coulomb_friction", {"force_N": 0.3})]),
            "lag": base.with_effects([Effect("actuator_lag", {"time_constant_s": 1e-3})]),
            "mode": base.with_effects([res]),
            "fractional delay": base.with_effects([Effect("time_delay", {"delay_s": 1.4e-3})]),
            "delay and mode": base.with_effects([Effect("time_delay", {"delay_s": 0.3e-3}), res]),
            "unstable": base.replace(controller=dataclasses.replace(base.controller, kp=base.controller.kp * 400))}


def test_a_long_closed_loop_run_returns_to_python_between_pieces_with_the_same_result(monkeypatch):
    """The closed-loop kernel (step, tune-feedforward, tune-pid, calibrate) runs in pieces too, its state (plant,
    observer, integral, command histories) carried from one to the next: bit for bit the one call's result,
    a diverging loop included (its NaN tail and the sample it left ±10 mm)."""
    import dataclasses

    import nanocal.sim.controller as C
    import nanocal.sim.plant as P

    refs = C.step_references(3e-4, 0.1, 1.2, 1000.0)
    calls = []
    kernel = C._closed_loop_kernel

    def counted(*args):
        calls.append((args[14], args[15]))
        return kernel(*args)

    monkeypatch.setattr(C, "_closed_loop_kernel", counted)
    for name, m in _closed_loop_cases().items():
        monkeypatch.setattr(P, "CHUNK_STEPS", 10**12)
        calls.clear()
        whole = C.simulate_closed_loop(m, refs, seed=4)
        assert calls == [(0, refs.position_m.size)]
        monkeypatch.setattr(P, "CHUNK_STEPS", 500)
        calls.clear()
        pieces = C.simulate_closed_loop(m, refs, seed=4)
        if name == "unstable":  # no piece after the one in which it left ±10 mm
            assert 0 < whole.unstable_at and calls[-1][0] <= whole.unstable_at < calls[-1][1], calls
        else:
            assert len(calls) > 5, (name, calls)
        assert all(b == c for (_, b), (c, _) in zip(calls, calls[1:]))  # piece after piece, none skipped
        for f in dataclasses.fields(whole):
            np.testing.assert_array_equal(getattr(whole, f.name), getattr(pieces, f.name), err_msg=f"{name}: {f.name}")


def test_no_kernel_call_of_a_long_run_exceeds_chunk_steps_sub_steps(monkeypatch):
    """What bounds the wait of Ctrl-C/SIGTERM: with the shipped CHUNK_STEPS, each open-loop and closed-loop
    kernel call of a 100 s run covers at most CHUNK_STEPS sub-steps (the bench's ``interrupt`` case times one
    such piece; a signal is answered when it returns)."""
    import nanocal.sim.controller as C
    import nanocal.sim.plant as P

    m = _closed_loop_cases()["delay and mode"]
    plant = P.compile_plant(m)
    nsub = P.required_substeps(plant, 1e-3, m.rig.dac_range_V)
    sizes: list[int] = []
    open_kernel, closed_kernel = P._open_loop_kernel, C._closed_loop_kernel
    monkeypatch.setattr(P, "_open_loop_kernel", lambda *a: (sizes.append(a[0].size - a[2] - 1), open_kernel(*a))[1])
    monkeypatch.setattr(C, "_closed_loop_kernel", lambda *a: (sizes.append(a[15] - a[14]), closed_kernel(*a))[1])
    u = 0.5 * np.sign(np.sin(np.arange(100_000) * 0.01))
    P.propagate(plant, u, 1e-3)
    opened = len(sizes)
    C.simulate_closed_loop(m, C.step_references(1e-4, 0.1, 100.0, 1000.0), seed=1)
    assert opened >= 3 and len(sizes) - opened >= 3, sizes
    assert max(sizes) * nsub <= P.CHUNK_STEPS, (max(sizes), nsub)


def test_the_sub_step_limit_is_the_simulator_s_and_names_the_model():
    import nanocal
    from nanocal.sim.plant import MAX_SUBSTEPS_PER_SAMPLE

    from nanocal.model import ForceLaw, LawSide

    m = default_model().replace(force_law=ForceLaw(LawSide(0.0, 1e14), LawSide(0.0, 2.0)))  # a stiffening of 1e14
    with pytest.raises(nanocal.InputError, match=f"more than the simulator's {MAX_SUBSTEPS_PER_SAMPLE}") as exc:
        nanocal.simulate(m, np.full(100, 0.01))
    assert exc.value.parameter == "model"


@pytest.mark.parametrize("rate", ["1e8", "1e9"])
@pytest.mark.parametrize("args", [["tune-pid", "--model", "fs.toml", "--no-report"],
                                  ["step", "--model", "fs.toml", "--target", "1e-4", "--no-report"]],
                         ids=["tune-pid", "step"])
def test_a_sample_rate_that_would_size_a_huge_run_is_refused_not_allocated(tmp_path, rate, args):
    """`rig.sample_rate_Hz = 1e9` in a model file: `nanocal tune-pid --model fs.toml` grew to 22 GB and was
    killed; at 1e8 tune-pid and step gave `internal error (MemoryError)`. One sample limit for every run."""
    from nanocal.signals import MAX_SAMPLES

    _rig_with(tmp_path, "sample_rate_Hz = 1000.0", f"sample_rate_Hz = {rate}", "fs.toml")
    p = run_cli(args, tmp_path, timeout=600)
    assert p.returncode == 2, p.stderr
    assert f"more than the limit of {MAX_SAMPLES}" in p.stderr and "MemoryError" not in p.stderr, p.stderr


def _fifo(path):
    import os

    os.mkfifo(path)
    return path


@pytest.mark.parametrize("make, args, said", [
    (lambda d: _fifo(d / "m.toml"), ["simulate", "--duration", "1", "--out", "o.csv", "--model", "m.toml", "--no-report"],
     "is a named pipe (FIFO), not a regular file"),
    (lambda d: None, ["simulate", "--duration", "1", "--out", "o.csv", "--model", "/dev/zero", "--no-report"],
     "/dev/zero: is a device, not a regular file"),
    (lambda d: (d / "m.toml").write_text("# padding\n" * 200_000), ["simulate", "--duration", "1", "--out", "o.csv",
                                                                     "--model", "m.toml", "--no-report"],
     "more than a model file's limit"),
    (lambda d: _fifo(d / "r.csv"), ["check", "r.csv"], "r.csv: is a named pipe (FIFO)"),
    (lambda d: _fifo(d / "r.csv"), ["identify", "r.csv", "--no-report"], "r.csv: is a named pipe (FIFO)"),
    (lambda d: _fifo(d / "run.json"), ["rerun", "run.json"], "run.json: is a named pipe (FIFO)"),
    (lambda d: None, ["rerun", "/dev/zero"], "/dev/zero: is a device"),
], ids=["model-fifo", "model-dev-zero", "model-2-MB", "record-fifo-check", "record-fifo-identify", "run-json-fifo",
        "run-json-dev-zero"])
def test_a_file_that_is_not_a_regular_file_or_is_far_too_big_is_refused_without_reading_it(tmp_path, make, args, said):
    """`--model /dev/zero` was read until memory ran out; a FIFO as `--model` blocked forever."""
    make(tmp_path)
    p = run_cli(args, tmp_path, timeout=600)  # a FIFO that is opened blocks: the timeout is the failure
    assert p.returncode == 2, p.stderr
    assert said in p.stderr and p.stderr.count("\n") == 1 and not (tmp_path / "o.csv").exists(), p.stderr


def test_rerun_of_a_forged_run_json_naming_dev_zero_is_refused_not_hashed(tmp_path):
    """A run.json whose input is /dev/zero hung `nanocal rerun` while hashing it."""
    import json

    (tmp_path / "prbs.csv").write_bytes((RESOURCES.parents[1] / "data" / "example-rig" / "prbs.csv").read_bytes())
    p = run_cli(["identify", "prbs.csv", "--report-dir", "rep", "--json"], tmp_path)
    assert p.returncode == 0, p.stderr
    meta = json.loads((tmp_path / "rep" / "run.json").read_text())
    meta["inputs"][0]["path"] = "/dev/zero"
    (tmp_path / "forged.json").write_text(json.dumps(meta))
    p = run_cli(["rerun", "forged.json"], tmp_path, timeout=600)
    assert p.returncode == 2 and "/dev/zero" in p.stderr and "is a device, not a regular file" in p.stderr, p.stderr


def test_a_million_sample_simulation_stays_under_two_gigabytes(tmp_path):
    """The stated memory bound: `nanocal simulate` of 10^6 samples (1000 s at 1 kHz), written to CSV, under 2 GB
    of peak resident memory (the child's ru_maxrss; nothing here depends on the machine's speed)."""
    import subprocess
    import sys

    code = ("import resource, sys; from nanocal.cli import main; rc = main(sys.argv[1:]); "
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr); sys.exit(rc)")
    p = subprocess.run([sys.executable, "-c", code, "simulate", "--duration", "1000", "--out", "o.csv", "--no-report"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=1200)
    assert p.returncode == 0, p.stderr
    peak_kb = int(p.stderr.strip().splitlines()[-1])
    assert peak_kb < 2 * 1024 * 1024, f"{peak_kb / 1024:.0f} MB"


@pytest.mark.parametrize("args, said", [
    (["--rig-mass", "1e-300"], "error: --rig-mass: the virtual rig cannot be simulated with this value"),
    (["--rig-mass", "1e-12"], "error: --rig-mass: the virtual rig cannot be simulated with this value"),
    (["--rig-mass", "1e-6"], "error: --rig-mass: the virtual rig cannot be simulated with this value"),
    (["--rig-damping", "1e9"], "error: --rig-damping: the virtual rig cannot be simulated with this value"),
    (["--rig-mass", "1e-3"], "error: the virtual stage set by --rig, --rig-mass, --rig-damping and --rig-resonance moves"),
], ids=["mass-1e-300", "mass-1e-12", "mass-1e-6", "damping-1e9", "mass-1e-3"])
def test_calibrate_s_single_value_overrides_go_through_the_model_file_s_checks(tmp_path, args, said):
    """`nanocal calibrate --rig-mass 1e-300` (also 1e-12, 1e-6) and `--rig-damping 1e9` gave `internal error
    (ValueError)`; `--rig-mass 1e-3` blamed data/wide.csv, a file that does not exist, and suggested --generic."""
    p = run_cli(["calibrate", *args, "--no-report"], tmp_path, timeout=600)
    assert p.returncode == 2, p.stderr
    line = p.stderr.strip().splitlines()[-1]
    assert line.startswith(said) and "internal error" not in line and "--generic" not in line, line
    assert "data/wide.csv" not in line


@pytest.mark.parametrize("gain, period, said", [
    ("1e300", "1e300", "error: --ultimate-gain and --ultimate-period give gains that are not finite"),
    ("80", "1e-9", "error: --ultimate-period = 1e-09 s is shorter than two samples at the rig's 1000 Hz"),
])
def test_tune_pid_never_writes_a_model_nanocal_refuses_to_read(tmp_path, gain, period, said):
    """`tune-pid --ultimate-gain 1e300 --ultimate-period 1e300 --out t.toml` wrote kd = inf (exit 0) and `step
    --model t.toml` refused it; a Tu of 1e-9 s gave ki = 1.75e11 and a step with 857 % error."""
    p = run_cli(["tune-pid", "--ultimate-gain", gain, "--ultimate-period", period, "--out", "t.toml", "--no-report"],
                tmp_path)
    assert p.returncode == 2 and p.stderr.strip().startswith(said), p.stderr
    assert not (tmp_path / "t.toml").exists()


def test_prbs_test_of_a_record_of_another_order_is_refused_with_the_order_it_has(tmp_path):
    """`prbs-test --measured` of a record whose PRBS order differs from `--order` exited 0 with a "resonance"
    of damping ratio 12 571 241 and missed the real 41.7 Hz mode."""
    p = run_cli(["prbs-test", "--order", "8", "--periods", "3", "--out", "p8.csv", "--no-report"], tmp_path)
    assert p.returncode == 0, p.stderr
    p = run_cli(["prbs-test", "--measured", "p8.csv", "--order", "10", "--no-report"], tmp_path)
    assert p.returncode == 2, p.stderr
    assert "repeats every 510 samples, the period of a PRBS of order 8" in p.stderr and "pass --order 8" in p.stderr
    import json

    p = run_cli(["prbs-test", "--measured", "p8.csv", "--order", "8", "--no-report", "--json"], tmp_path)
    assert p.returncode == 0, p.stderr
    modes = json.loads(p.stdout)["resonances_hz"]
    assert any(abs(f - 41.7) < 1.5 for f in modes), modes


def test_no_resonance_is_reported_with_a_damping_ratio_a_mode_cannot_have(monkeypatch):
    """A local fit that gives a damping ratio of 12 571 241 (the issue's) or any >= 1 is no resonance:
    detect_resonances drops it and keeps the real one."""
    import numpy as np

    from nanocal.analysis.frequency import FRF, Estimate, Resonance, detect_resonances
    from nanocal.analysis.frequency import estimates as E

    f = np.linspace(1, 200, 400)
    s_ = 2j * np.pi * f
    w = 2 * np.pi * 41.7
    h = w * w / (s_ * s_ + 2 * 0.03 * w * s_ + w * w)
    est = Estimate(FRF(f, h, np.ones_like(f)), np.ones_like(f, dtype=bool), "test", float(f[1] - f[0]), 8)
    real = E.find_resonances(est.frf)
    assert real, "the test's FRF has its 41.7 Hz mode"
    i = int(np.argmin(np.abs(f - 31.57)))
    bogus = Resonance(31.57, float(abs(h[i])) * 1.5, 12_571_241.0, float(f[i]))
    monkeypatch.setattr(E, "find_resonances", lambda *a, **k: [bogus] + list(real))
    mag = np.abs(h).copy()
    mag[i] = 10 * mag.max()  # make the bogus one a local maximum, as it was in the record
    est = Estimate(FRF(f, h * (mag / np.abs(h)), np.ones_like(f)), est.usable, "test", est.resolution_Hz, 8)
    found = detect_resonances(est)
    assert [round(r.frequency_Hz) for r in found] == [round(real[0].frequency_Hz)], found


@pytest.mark.parametrize("args", [["simulate", "--duration", "1", "--no-report", "--out"],
                                  ["identify", "prbs.csv", "--no-report", "--out"]], ids=["simulate", "identify"])
def test_out_names_the_file_system_can_hold_are_written_and_longer_ones_refused(tmp_path, args):
    """`--out` names of 256+ bytes gave `internal error (OSError: [Errno 36])`; a legal 255-byte name was refused
    because the temporary name was longer."""
    (tmp_path / "prbs.csv").write_bytes((RESOURCES.parents[1] / "data" / "example-rig" / "prbs.csv").read_bytes())
    ext = ".csv" if args[0] == "simulate" else ".toml"
    ok, long = "a" * (255 - len(ext)) + ext, "b" * (256 - len(ext)) + ext
    p = run_cli([*args, ok], tmp_path)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / ok).is_file() and not [f for f in tmp_path.iterdir() if f.name.endswith(".tmp")]
    p = run_cli([*args, long], tmp_path)
    assert p.returncode == 2 and "the file name is 256 bytes long, more than the 255" in p.stderr, p.stderr
    assert "internal error" not in p.stderr


def _fill_the_disk_at_report_html(monkeypatch):
    """The report's writer fails with ENOSPC at report.html (the disk is full by then); returns the real writer."""
    import errno

    import nanocal.report.run as run_mod

    real = run_mod.atomic_write_text

    def full(path, *a, **k):
        if str(path).endswith("report.html"):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, *a, **k)

    monkeypatch.setattr(run_mod, "atomic_write_text", full)
    return real


def test_a_full_disk_is_said_in_one_line_and_nothing_of_the_run_is_published(tmp_path, monkeypatch, capsys):
    """`simulate --out o.csv --report-dir <full disk>/rep` gave `internal error (OSError: [Errno 28])`, exit 1,
    and still published o.csv. The disk fills while the report is written (report.html)."""
    from nanocal.cli import main

    _fill_the_disk_at_report_html(monkeypatch)
    monkeypatch.chdir(tmp_path)
    rc = main(["simulate", "--duration", "1", "--out", "o.csv", "--report-dir", "rep"])
    err = capsys.readouterr().err.strip()
    assert rc == 1, err
    assert err.startswith("error: no space left on the device (") and "the run stopped" in err and "\n" not in err
    assert "internal error" not in err
    assert not (tmp_path / "o.csv").exists() and not (tmp_path / "rep").exists()
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".o.csv")]  # no staged record left


@pytest.mark.parametrize("args, outs", [
    (["identify", "prbs.csv", "--out", "m.toml"], ["m.toml"]),
    (["tune-pid", "--out", "m.toml"], ["m.toml"]),
    (["step", "--target", "1e-4", "--duration", "0.5", "--out", "s.csv"], ["s.csv"]),
    (["prbs-test", "--order", "6", "--periods", "2", "--out", "p.csv"], ["p.csv"]),
    (["prbs-test", "--order", "6", "--export-only", "x.mat"], ["x.mat", "x.csv"]),
    (["tune-feedforward", "--simulate", "--duration", "0.5", "--targets", "1e-4,-1e-4", "--out", "m.toml"],
     ["m.toml"]),
], ids=["identify", "tune-pid", "step", "prbs-test", "export-only", "tune-feedforward"])
def test_no_out_file_of_a_run_whose_report_fails_is_published(tmp_path, monkeypatch, capsys, args, outs):
    """Every command's --out (a model, a record, an exported excitation) is written under a hidden name and
    published only when the run completes: the disk fills while report.html is written (ENOSPC), exit 1, and
    no --out file and no hidden staged one is left (identify, tune-pid, step and the others wrote theirs first)."""
    from nanocal.cli import main

    (tmp_path / "prbs.csv").write_bytes((RESOURCES.parents[1] / "data" / "example-rig" / "prbs.csv").read_bytes())
    real = _fill_the_disk_at_report_html(monkeypatch)
    monkeypatch.chdir(tmp_path)
    rc = main([*args, "--report-dir", "rep"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and err.splitlines()[-1].startswith("error: no space left on the device ("), err
    left = sorted(p.name for p in tmp_path.iterdir() if p.name not in ("prbs.csv", ".rep.partial"))
    assert left == [], left  # (the unfinished report stays hidden, marked INCOMPLETE)
    for name in outs:  # the same run with room on the disk publishes them
        assert not (tmp_path / name).exists()
    monkeypatch.setattr("nanocal.report.run.atomic_write_text", real)
    assert main([*args, "--no-report"]) == 0, capsys.readouterr().err
    assert all((tmp_path / name).is_file() for name in outs)
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


@pytest.mark.parametrize("args, said", [
    (["simulate", "--signal", "sine", "--frequency", "0", "--out", "z.csv", "--no-report"],
     "error: --frequency must be > 0 Hz, got 0"),
    (["simulate", "--signal", "step", "--levels", "1,,2", "--out", "z.csv", "--no-report"],
     "error: --levels has an empty item in '1,,2'"),
    (["chirp-test", "--f1", "500", "--out", "z.csv", "--no-report"],
     "error: --f1 = 500 Hz is not below the Nyquist frequency 500 Hz"),
    (["tune-feedforward", "STEPS", "--rig", "RIG", "--no-report"],
     "error: --rig: it applies to the simulated steps (--simulate) only"),
    (["tune-feedforward", "STEPS", "--targets", "1e-4", "--no-report"],
     "error: --targets: it applies to the simulated steps (--simulate) only"),
], ids=["sine-0-Hz", "levels-empty-item", "chirp-at-nyquist", "ff-records-with-rig", "ff-records-with-targets"])
def test_what_a_run_would_silently_ignore_or_make_of_nothing_is_refused(tmp_path, args, said):
    """Accepted silently before: an all-zero sine at 0 Hz, `--levels 1,,2` read as 1,2, a chirp up to the Nyquist
    frequency, and tune-feedforward's --rig and --targets, which a run on record files ignores."""
    steps = sorted(str(p) for p in (RESOURCES.parents[1] / "data" / "example-rig" / "steps").glob("*.csv"))
    argv = []
    for a in args:
        argv += steps if a == "STEPS" else [str(RESOURCES / "virtual_rig.toml")] if a == "RIG" else [a]
    p = run_cli(argv, tmp_path)
    assert p.returncode == 2 and p.stderr.strip().startswith(said), p.stderr
    assert not (tmp_path / "z.csv").exists()


def test_a_measured_prbs_test_reports_the_record_s_own_values_not_option_defaults(tmp_path):
    """`prbs-test --measured --json` reported the options' defaults (periods 4, seed 0) for a record of its own."""
    import json

    assert run_cli(["prbs-test", "--order", "8", "--periods", "3", "--out", "p8.csv", "--no-report"],
                   tmp_path).returncode == 0
    p = run_cli(["prbs-test", "--measured", "p8.csv", "--order", "8", "--no-report", "--json"], tmp_path)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["periods"] == 3 and out["seed"] is None and out["simulated"] is False


def test_a_diverging_simulation_says_so_and_not_that_a_file_it_never_wrote_has_nan(tmp_path):
    """A softening cubic model in `simulate` said "o.csv: column 'position_m' has NaN at row 17" about a file it
    never wrote."""
    import nanocal

    nanocal.default_model().with_effects([nanocal.Effect("cubic_stiffness", {"cubic_coefficient": -1e14})]).save(
        tmp_path / "soft.toml")
    p = run_cli(["simulate", "--duration", "2", "--amplitude", "2", "--out", "o.csv", "--model", "soft.toml",
                 "--no-report"], tmp_path)
    assert p.returncode == 1, p.stderr
    line = p.stderr.strip().splitlines()[-1]
    assert line.startswith("error: the simulation diverged at t = ") and "softens" in line and "NaN" not in line, line
    assert not (tmp_path / "o.csv").exists()


def test_a_time_column_in_ms_is_told_apart_from_a_voltage_in_mv_by_the_record_s_own_dynamics(tmp_path):
    """A 1 Hz-stamped record (time in ms) with a very soft model (k = 1e-3 N/m: the rate check against the
    model's natural frequency passes) gave m = 2.48e6 kg, exit 0. A time slip makes m grow as c squared (k
    stays); a column's unit scales m, c and k alike."""
    import csv

    _rig_with(tmp_path, "stiffness_N_per_m = 129460.0", "stiffness_N_per_m = 1e-3", "soft.toml")
    rows = list(csv.reader(open(RESOURCES.parents[1] / "data" / "example-rig" / "prbs.csv")))
    with open(tmp_path / "ms.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(rows[0])
        for r in rows[1:]:
            w.writerow([f"{float(r[0]) * 1e3:.6g}", *r[1:]])
    p = run_cli(["identify", "ms.csv", "--model", "soft.toml", "--no-report"], tmp_path)
    assert p.returncode == 2, p.stderr
    assert "time column is not in seconds" in p.stderr and "--time-unit ms" in p.stderr, p.stderr
    p = run_cli(["identify", "ms.csv", "--model", "soft.toml", "--time-unit", "ms", "--no-report", "--json"], tmp_path)
    assert p.returncode == 2 and "time column is not in seconds" not in p.stderr  # now the model's k is the slip


@pytest.mark.parametrize("change, said", [
    ("position", "position_m moves opposite to reference_m"),
    ("voltage", "the command voltage_V is at the DAC's ±10 V over the settled part"),
], ids=["opposite-motion", "saturated-command"])
def test_tune_feedforward_refuses_steps_that_say_nothing_of_the_law(tmp_path, change, said):
    """`tune-feedforward` accepted a step record whose position moves opposite to its reference (errorL 25 043,
    "before" error -201 %) and a 10 V saturated command (errorL 212 615 N/m, no warning)."""
    import csv

    steps = RESOURCES.parents[1] / "data" / "example-rig" / "steps"
    rows = list(csv.reader(open(steps / "step_+1mm.csv")))
    head = rows[0]
    ip, iv, it = head.index("position_m"), head.index("voltage_V"), head.index("time_s")
    with open(tmp_path / "bad.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        for r in rows[1:]:
            if change == "position":
                r[ip] = repr(-float(r[ip]))
            elif float(r[it]) > 0.5:
                r[iv] = "10"
            w.writerow(r)
    p = run_cli(["tune-feedforward", "bad.csv", str(steps / "step_-1mm.csv"), "--no-report"], tmp_path)
    assert p.returncode == 2 and said in p.stderr and "bad.csv" in p.stderr, p.stderr


# ---- item 11: identify --generic of values near the reader's limit ---------------------------------------------


def _scaled(src, dest, position_scale: float, voltage_scale: float):
    import pandas as pd

    d = pd.read_csv(src)
    d["position_m"] *= position_scale
    d["voltage_V"] *= voltage_scale
    d.to_csv(dest, index=False)
    return dest


def _json(p):
    import json

    assert "RuntimeWarning" not in p.stderr and "overflow" not in p.stderr, p.stderr
    return json.loads(p.stdout)


PRBS = "independent_rig/prbs.csv"  # an independent simulator's record (tests/data/independent_rig/README.md)


@pytest.mark.parametrize("sx, su", [(1e25, 1e25), (1e-25, 1e-25), (1e20, 1.0), (1.0, 1e20), (1e-20, 1.0),
                                    (1e6, 1.0), (1.0, 1e3)],
                         ids=["both 1e25", "both 1e-25", "position 1e20", "voltage 1e20", "position 1e-20",
                              "position in um", "voltage in mV"])
def test_identify_generic_is_the_same_fit_in_any_units_within_the_stated_range(tmp_path, sx, su):
    """`nanocal identify rec.csv --generic --json` of the independent rig's PRBS with its position column times sx
    and its voltage times su: no RuntimeWarning on stderr (there was `overflow encountered in square` near
    1e90), and the fit of the unscaled record, its units moved: m, c and k times su/sx (G = g/(m s^2 + c s + k)
    scales by sx/su), the same fit % and residual test. A position in µm was refused: the model's checks saw
    the new m with the old k."""
    from tests.helpers import TEST_DATA

    src = TEST_DATA / PRBS
    base = _json(run_cli(["identify", src, "--generic", "--no-report", "--json"], tmp_path, check_rc=0))
    rec = _scaled(src, tmp_path / "scaled.csv", sx, su)
    got = _json(run_cli(["identify", rec, "--generic", "--no-report", "--json"], tmp_path, check_rc=0))
    for key in ("mass_kg", "damping_Ns_per_m", "stiffness_N_per_m"):
        assert got["physical"][key] == pytest.approx(base["physical"][key] * su / sx, rel=1e-6), key
    assert got["fit_percent"]["working"] == pytest.approx(base["fit_percent"]["working"], abs=1e-6)
    assert got["residual_test"]["passed"] == base["residual_test"]["passed"]
    assert got["residual_test"]["cross_p"] == pytest.approx(base["residual_test"]["cross_p"], rel=1e-6, abs=1e-300)


@pytest.mark.parametrize("sx, su, said", [
    (1e90, 1e90, "column 'voltage_V' reaches"),
    (1e40, 1.0, "column 'position_m' reaches"),
    (1e-40, 1.0, "identified model is out of range (linear.mass_kg = "),
    (1.0, 1e-40, "identified model is out of range (linear.mass_kg = "),
], ids=["1e90 (the issue's)", "position 1e40", "position 1e-40", "voltage 1e-40"])
def test_a_generic_record_beyond_the_stated_range_is_refused_in_one_line(tmp_path, sx, su, said):
    """`nanocal identify rec.csv --generic --out m.toml`: a column beyond ±1e30 is refused by the reader (nanocal
    computes with magnitudes up to 1e30), and units that give m, c or k outside 1e-30..1e30 are refused by identify
    (it wrote `m.toml` with mass_kg = 2.5e-90, which `diagnose --model m.toml` then refused to read)."""
    from tests.helpers import TEST_DATA

    rec = _scaled(TEST_DATA / PRBS, tmp_path / "scaled.csv", sx, su)
    p = run_cli(["identify", rec, "--generic", "--no-report", "--out", "m.toml"], tmp_path, check_rc=2)
    lines = p.stderr.strip().splitlines()
    assert lines[-1].startswith("error: ") and said in lines[-1] and "Traceback" not in p.stderr, p.stderr
    assert "RuntimeWarning" not in p.stderr and not (tmp_path / "m.toml").exists()


def test_a_model_nanocal_would_refuse_to_read_is_never_saved(tmp_path):
    """The model's magnitude checks hold for a model built in code as for a file (replace() checks them), and
    save() reads its own text back before writing."""
    import dataclasses

    import nanocal

    m = default_model()
    with pytest.raises(ValueError, match="outside the magnitudes"):
        m.with_linear(mass_kg=1e-40)
    forged = dataclasses.replace(m, linear=dataclasses.replace(m.linear, mass_kg=1e-40))  # around the checks
    with pytest.raises(nanocal.InputError, match="outside the magnitudes"):
        forged.save(tmp_path / "m.toml")
    assert not (tmp_path / "m.toml").exists()


def test_compare_and_diagnose_of_a_generic_record_in_other_units_are_not_cut_at_the_rig_s_current_limit(tmp_path):
    """`identify v.csv --generic --out m.toml; compare v.csv --generic --model m.toml` of a record whose input is in
    mV (up to 100 units): compare said 9.9 % (the rig's 10 A current limit clipped the simulation) where identify
    said 95.3 %; now compare gives identify's fit (at 1e25 units too), and diagnose names what it names on the
    unscaled record with the same fit after."""
    from tests.helpers import TEST_DATA

    fits, named = {}, {}
    for name, sx, su in (("base", 1.0, 1.0), ("mV", 1.0, 1e3), ("1e25", 1e25, 1e25)):
        rec = _scaled(TEST_DATA / PRBS, tmp_path / f"{name}.csv", sx, su)
        ident = _json(run_cli(["identify", rec, "--generic", "--no-report", "--out", f"{name}.toml", "--json"],
                              tmp_path, check_rc=0))
        cmp_ = _json(run_cli(["compare", rec, "--generic", "--model", f"{name}.toml", "--no-report", "--json"],
                             tmp_path, check_rc=0))
        assert cmp_["models"][0]["fit_percent"] == pytest.approx(ident["fit_percent"]["working"], abs=1e-3), name
        if name == "1e25":
            continue
        dg = _json(run_cli(["diagnose", rec, "--generic", "--model", f"{name}.toml", "--no-report", "--json"],
                           tmp_path, check_rc=0))
        fits[name], named[name] = dg["fit_percent"]["after"], [e["effect"] for e in dg["effects"]]
    assert named["mV"] == named["base"] and named["base"], named
    assert fits["mV"] == pytest.approx(fits["base"], abs=1e-3)


# ---- item 13: a record at a low signal-to-noise ratio ------------------------------------------------------------


def _noisy(tmp_path, noise_m: float, seed: int = 1, name: str = "noisy.csv", signal: bool = True):
    """The independent rig's PRBS (order 10, 2 ms bits, ±0.1 V; its truth in truth.json) with white noise of
    noise_m rms added to its position (200 µm on its 40 µm rms: about -14 dB)."""
    import pandas as pd

    from tests.helpers import TEST_DATA

    d = pd.read_csv(TEST_DATA / PRBS)
    noise = np.random.default_rng(seed).normal(0.0, noise_m, len(d))
    d["position_m"] = (d["position_m"] if signal else 0.0) + noise
    d.to_csv(tmp_path / name, index=False)
    return name


@pytest.mark.parametrize("args", [["identify", "noisy.csv", "--no-report"],
                                  ["prbs-test", "--measured", "noisy.csv", "--no-report"]], ids=["identify", "prbs-test"])
def test_a_low_snr_record_is_refused_by_default_and_the_refusal_names_the_option(tmp_path, args):
    """`nanocal identify noisy.csv` (200 µm white noise on the PRBS, about -14 dB): refused as not responding, exit
    2, in one line that now names --accept-low-snr."""
    _noisy(tmp_path, 200e-6)
    p = run_cli(args, tmp_path, check_rc=2)
    line = p.stderr.strip().splitlines()[-1]
    assert line.startswith("error: noisy.csv: position_m does not respond to voltage_V") and "--accept-low-snr" in line


def test_identify_accept_low_snr_fits_it_with_a_warning_and_uncertainties_that_cover_the_truth(tmp_path):
    """`nanocal identify noisy.csv --accept-low-snr --json`: exit 0, a warning that says so, and m, c within three
    of the reported standard deviations of the independent simulator's truth (m 2.1 kg, c 60 N s/m); the fit % is
    what that noise leaves (under 10 %)."""
    import json

    from tests.helpers import TEST_DATA

    truth = json.loads((TEST_DATA / "independent_rig" / "truth.json").read_text())
    _noisy(tmp_path, 200e-6)
    p = run_cli(["identify", "noisy.csv", "--accept-low-snr", "--no-report", "--json"], tmp_path, check_rc=0)
    got = json.loads(p.stdout)
    assert any("accepted at a low signal-to-noise ratio, as asked" in w for w in got["warnings"]), got["warnings"]
    assert "low signal-to-noise" in p.stderr
    for key, true in (("mass_kg", truth["m_kg"]), ("damping_Ns_per_m", truth["c_Ns_per_m"])):
        assert abs(got["physical"][key] - true) < 3 * got["uncertainty"][key], (key, got["physical"][key], true)
    assert 0 < got["fit_percent"]["working"] < 10


def test_accept_low_snr_still_finds_nothing_in_noise(tmp_path):
    """`nanocal identify pure.csv --accept-low-snr` of white noise against the PRBS: the option waives the response
    test only; the fit's own determinacy test still refuses it (exit 1, "did not find a model"): no model from noise."""
    _noisy(tmp_path, 200e-6, name="pure.csv", signal=False)
    p = run_cli(["identify", "pure.csv", "--accept-low-snr", "--no-report", "--out", "m.toml"], tmp_path, check_rc=1)
    assert "did not find a model" in p.stderr.strip().splitlines()[-1] and not (tmp_path / "m.toml").exists()


def test_prbs_test_and_diagnose_accept_a_low_snr_record_with_a_warning(tmp_path):
    """`nanocal prbs-test --measured noisy.csv --accept-low-snr --json` and `nanocal diagnose noisy.csv --model m.toml
    --accept-low-snr --json`: exit 0, the warning in the JSON; without a measured record the option is refused
    (a simulated record always responds)."""
    import json

    _noisy(tmp_path, 200e-6)
    pr = json.loads(run_cli(["prbs-test", "--measured", "noisy.csv", "--accept-low-snr", "--no-report", "--json"],
                            tmp_path, check_rc=0).stdout)
    assert any("low signal-to-noise" in w for w in pr["warnings"]), pr["warnings"]
    run_cli(["identify", "noisy.csv", "--accept-low-snr", "--no-report", "--out", "m.toml"], tmp_path, check_rc=0)
    p = run_cli(["diagnose", "noisy.csv", "--model", "m.toml", "--no-report", "--json"], tmp_path, check_rc=2)
    assert "--accept-low-snr" in p.stderr.strip().splitlines()[-1]
    dg = json.loads(run_cli(["diagnose", "noisy.csv", "--model", "m.toml", "--accept-low-snr", "--no-report", "--json"],
                            tmp_path, check_rc=0).stdout)
    assert any("low signal-to-noise" in w for w in dg["warnings"]), dg["warnings"]
    p = run_cli(["prbs-test", "--accept-low-snr", "--no-report"], tmp_path, check_rc=2)
    assert "--accept-low-snr applies to a measured record" in p.stderr


def test_an_interrupt_during_the_diagnosis_s_jacobian_stops_its_threads_at_their_next_piece(monkeypatch):
    """The diagnosis simulates its Jacobian's columns in threads; Ctrl-C reaches the main thread only. A column
    that raises KeyboardInterrupt (as the main thread's wait would) now cancels the columns not started and stops
    the running ones at their simulation's next piece (sim.plant.STOP), not after the whole record; STOP is clear
    again afterwards and the next simulation runs to its end. No timing: the running column's second piece
    waits until STOP is set (a generous timeout only bounds a failing run)."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    import nanocal.sim.plant as P
    from nanocal.analysis.diagnose import fit as F

    monkeypatch.setattr(P, "CHUNK_STEPS", 2000)
    monkeypatch.setattr(F, "_POOL", ThreadPoolExecutor(max_workers=2))
    plant = P.compile_plant(default_model())
    u = 0.1 * np.sign(np.sin(np.arange(20_000) * 0.01))
    kernel, calls, started = P._open_loop_kernel, [], threading.Event()

    def counted(*a):
        calls.append(a[0].size)
        if len(calls) > 1:
            P.STOP.wait(timeout=60)
        started.set()
        return kernel(*a)

    monkeypatch.setattr(P, "_open_loop_kernel", counted)

    def column(i):
        if i == 0:
            started.wait(timeout=60)
            raise KeyboardInterrupt
        return P.propagate(plant, u, 1e-3)[0][:, 0]

    with pytest.raises(KeyboardInterrupt):
        F._columns(column, 4)
    # of the run's many pieces: the running column's two, and one of the column that the first thread may
    # have taken up before the cancel (column 3 is cancelled: both threads are busy then)
    assert 1 <= len(calls) <= 3, len(calls)
    assert not P.STOP.is_set()
    after: list[int] = []
    monkeypatch.setattr(P, "_open_loop_kernel", lambda *a: (after.append(a[0].size), kernel(*a))[1])
    P.propagate(plant, u, 1e-3)
    assert len(after) > 10


# ---- issue 34 item 11: each input answered as a user expects, converted or refused in one line at the start ----


def _one_error_line(p, code: int = 2) -> str:
    assert p.returncode == code, (p.returncode, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in p.stderr, p.stderr
    assert "internal error" not in lines[0], lines[0]
    return lines[0]


def test_a_gzipped_csv_with_more_lines_than_the_sample_limit_is_refused_while_it_is_read(tmp_path):
    """A gzipped CSV that unpacked to 0.94 GiB (under the 1 GiB cap) gave `internal error (MemoryError)` after
    6.8 GB: the cap follows the 5 M-sample limit, counted while the file is unpacked in pieces. 31 MB of text
    (5.2 M short lines) in a gzip of about 140 kB stands for it."""
    import gzip
    import subprocess
    import sys

    from nanocal.signals import MAX_SAMPLES

    n = MAX_SAMPLES + 200_000
    (tmp_path / "big.csv.gz").write_bytes(gzip.compress(b"time_s,voltage_V,position_m\n" + b"0,0,0\n" * n, 1))
    assert (tmp_path / "big.csv.gz").stat().st_size < 1_000_000
    line = _one_error_line(run_cli(["check", "big.csv.gz"], tmp_path))
    assert f"big.csv.gz: holds more than {MAX_SAMPLES + 100_000} lines: a record may have at most {MAX_SAMPLES}" in line
    # memory stays bounded: the child's peak resident memory is far below what the whole file's lines would take
    code = ("import resource, sys; from nanocal.cli import main; rc = main(sys.argv[1:]); "
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr); sys.exit(rc)")
    p = subprocess.run([sys.executable, "-c", code, "check", "big.csv.gz"], cwd=tmp_path, capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 2 and int(p.stderr.strip().splitlines()[-1]) < 1024 * 1024, p.stderr  # < 1 GB


def _prbs_rows():
    import csv

    rows = list(csv.reader(open(RESOURCES.parents[1] / "data" / "example-rig" / "prbs.csv")))
    return rows[0][:3], [r[:3] for r in rows[1:]]


def _write_scaled(path, units_row, sx: float = 1.0, su: float = 1.0):
    import csv

    header, rows = _prbs_rows()
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        if units_row:
            w.writerow(units_row)
        for t, u, x in rows:
            w.writerow([t, repr(float(u) * su), repr(float(x) * sx)])


def test_a_units_row_in_mv_or_um_is_converted_and_one_that_contradicts_the_option_is_refused(tmp_path):
    """An 8 mV PRBS written in mV under a units row `s,mV,m` was identified as a stage 1 000 times heavier (the
    units row read, then ignored). Now the row's units are converted (the mass is the SI record's) and said in
    the reading's processing; a row that contradicts --position-unit or --voltage-unit is refused in one line."""
    import json

    header, rows = _prbs_rows()
    _write_scaled(tmp_path / "si.csv", None)
    _write_scaled(tmp_path / "mv.csv", ["s", "mV", "m"], su=1e3)
    _write_scaled(tmp_path / "um.csv", ["[s]", "[V]", "[µm]"], sx=1e6)
    masses = {}
    for name in ("si", "mv", "um"):
        p = run_cli(["identify", f"{name}.csv", "--no-report", "--json"], tmp_path)
        assert p.returncode == 0, p.stderr
        out = json.loads(p.stdout)
        masses[name] = out["physical"]["mass_kg"]
        said = " ".join(out["reading"][0]["processing"])
        if name == "mv":
            assert "voltage_V was in mV, multiplied by 0.001 to V" in said, said
        if name == "um":
            assert "position_m was in um, multiplied by 1e-06 to m" in said, said
    assert masses["mv"] == pytest.approx(masses["si"], rel=1e-9) and masses["um"] == pytest.approx(masses["si"], rel=1e-9)
    line = _one_error_line(run_cli(["identify", "mv.csv", "--voltage-unit", "V", "--no-report"], tmp_path))
    assert "the units row gives column 'voltage_V' in mV, but it is read in V; pass --voltage-unit mV" in line, line
    line = _one_error_line(run_cli(["check", "um.csv", "--position-unit", "mm"], tmp_path))
    assert "gives column 'position_m' in µm, but it is read in mm; pass --position-unit um" in line, line


def test_a_micrometre_file_is_read_with_position_unit_and_identify_generic_gives_si(tmp_path):
    """A µm file was refused, and with --generic gave m = 1.4e-6 "kg": with --position-unit um it is read in
    metres (the same samples as the SI file, to rounding) and identify --generic reports the SI record's mass."""
    import json

    import nanocal

    _write_scaled(tmp_path / "si.csv", None)
    _write_scaled(tmp_path / "um.csv", None, sx=1e6)
    line = _one_error_line(run_cli(["check", "um.csv"], tmp_path))
    assert "pass --position-unit um (or mm, nm) to convert on reading, or pass --generic" in line, line
    a, b = nanocal.read_record(tmp_path / "si.csv"), nanocal.read_record(tmp_path / "um.csv", position_unit="um")
    np.testing.assert_allclose(b.position_m, a.position_m, rtol=1e-12, atol=0)
    mass = {}
    for name, extra in (("si", []), ("um", ["--position-unit", "um"])):
        p = run_cli(["identify", f"{name}.csv", "--generic", *extra, "--no-report", "--json"], tmp_path)
        assert p.returncode == 0, p.stderr
        mass[name] = json.loads(p.stdout)["physical"]["mass_kg"]
    assert mass["um"] == pytest.approx(mass["si"], rel=1e-9) and 0.5 < mass["si"] < 10, mass


@pytest.mark.parametrize("where", ["key", "section", "value"])
def test_a_model_file_with_a_100_000_character_name_is_refused_naming_it_briefly(tmp_path, where):
    """A model file with a 100 000-character key, section or value echoed the whole name in a 100 kB error line."""
    long = "k" * 100_000
    text = (RESOURCES / "thesis_rig.toml").read_text()
    text = {"key": text.replace("[linear]", f"[linear]\n{long} = 1.0", 1),
            "section": text + f"\n[{long}]\nx = 1\n",
            "value": text.replace("mass_kg = 1.824", f'mass_kg = "{long}"', 1)}[where]
    assert long in text
    (tmp_path / "m.toml").write_text(text)
    line = _one_error_line(run_cli(["simulate", "--duration", "1", "--out", "o.csv", "--model", "m.toml",
                                    "--no-report"], tmp_path))
    assert len(line) < 400 and "k" * 60 + "…" in line and "characters)" in line, line[:500]
    assert not (tmp_path / "o.csv").exists()


def _no_simulation(monkeypatch):
    """Any simulation of the run fails the test: what is checked must be refused before any work."""
    import nanocal.workflows.rig as rig

    def never(*a, **k):
        raise AssertionError("the run computed before refusing its --out")

    monkeypatch.setattr(rig, "open_loop", never)


@pytest.mark.parametrize("make, said", [
    (lambda d: (d / "o.csv").symlink_to(d / "nowhere.csv"), "is a symbolic link to"),
    (lambda d: (d / "o.csv").mkdir(), "o.csv"),
    (lambda d: (d / "sub").write_text("a file"), "is not a folder"),
], ids=["dangling-symlink", "a-folder", "parent-is-a-file"])
def test_out_is_checked_before_any_work_and_never_written_under_another_name(tmp_path, monkeypatch, make, said):
    """A dangling symlink as --out was found only at the end, and a file was written under another name; an
    unwritable --out was refused only after the computation, naming a hidden temporary file."""
    make(tmp_path)
    out = "sub/o.csv" if (tmp_path / "sub").exists() else "o.csv"
    before = sorted(p.name for p in tmp_path.iterdir())
    _no_simulation(monkeypatch)
    p = run_cli(["simulate", "--duration", "1", "--out", out, "--no-report"], tmp_path)
    line = _one_error_line(p)
    assert said in line and ".tmp" not in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written, under any name
    assert not (tmp_path / "nowhere.csv").exists()


def test_out_in_a_read_only_folder_is_refused_before_any_work(tmp_path, monkeypatch):
    """(as a user who is not root: root may write in a folder without write permission, and then does)"""
    import os

    if os.geteuid() == 0:
        pytest.skip("root writes in read-only folders; the dangling-link and parent cases cover the check")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        _no_simulation(monkeypatch)
        line = _one_error_line(run_cli(["simulate", "--duration", "1", "--out", "ro/o.csv", "--no-report"], tmp_path))
        assert "is not writable" in line and ".tmp" not in line, line
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o755)


def test_a_step_whose_loop_runs_away_exits_1_in_one_line(tmp_path):
    """`step --ki 1e12` (the integral winds up: the stage sits a millimetre from a 0.1 mm target) exited 0 with
    "did not settle"."""
    line = _one_error_line(run_cli(["step", "--target", "1e-4", "--ki", "1e12", "--no-report"], tmp_path), code=1)
    assert "ran away instead of holding its target" in line, line
    p = run_cli(["step", "--target", "1e-4", "--no-report"], tmp_path)  # the thesis's gains hold it
    assert p.returncode == 0, p.stderr


def test_prbs_test_of_a_chirp_record_is_refused_in_one_line(tmp_path):
    """`prbs-test --measured` of a chirp record was accepted, with "holds 1 whole PRBS period"."""
    chirp = RESOURCES.parents[1] / "data" / "example-rig" / "chirp.csv"
    line = _one_error_line(run_cli(["prbs-test", "--measured", str(chirp), "--no-report"], tmp_path))
    assert "not a PRBS record" in line and "chirp-test --measured" in line, line


def test_a_csv_s_problems_are_named_in_one_line_each_with_its_option(tmp_path):
    """A CSV's problems came one per run (comment, then separator, then the decimal mark, then units: four round
    trips) and the hints named Python parameters (`skip_rows N`, `sep ';'`) instead of the options."""
    header, rows = _prbs_rows()
    text = "# logger v2\n" + ";".join(header) + "\nms;V;m\n" + "".join(
        f"{float(t) * 1e3:g};{u.replace('.', ',')};{x.replace('.', ',')}\n" for t, u, x in rows)
    (tmp_path / "lab.csv").write_text(text)
    line = _one_error_line(run_cli(["check", "lab.csv"], tmp_path))
    assert "lab.csv: 4 problems:" in line, line
    for hint in ("pass --comment '#'", "pass --skip-rows N", "pass --sep ';'", "pass --decimal ','",
                 "pass --time-unit ms"):
        assert hint in line, (hint, line)
    for python in ("skip_rows", "sep ';'", "time_unit", "comment '#'"):
        assert f"pass {python}" not in line, line
    p = run_cli(["check", "lab.csv", "--comment", "#", "--sep", ";", "--decimal", ",", "--time-unit", "ms"], tmp_path)
    assert p.returncode == 0, p.stderr


def test_compare_refuses_one_model_file_under_two_spellings(tmp_path):
    """`compare --model m.toml --model dir/../m.toml` compared a file with itself (the same spelling twice was
    refused)."""
    (tmp_path / "m.toml").write_bytes((RESOURCES / "thesis_rig.toml").read_bytes())
    (tmp_path / "dir").mkdir()
    prbs = str(RESOURCES.parents[1] / "data" / "example-rig" / "prbs.csv")
    line = _one_error_line(run_cli(["compare", prbs, "--model", "m.toml", "--model", "dir/../m.toml", "--no-report"],
                                   tmp_path))
    assert "the same model file is given twice" in line and "dir/../m.toml" in line, line


def test_a_report_that_fails_to_be_written_leaves_no_partial_folder(tmp_path, monkeypatch, capsys):
    """A failed `simulate --report-dir` on a full disk left 168 kB of `.rep.partial`: every write of the report
    fails with ENOSPC after the first figure (the disk fills), and nothing of the run is left."""
    import errno

    from pathlib import Path

    import nanocal.report.run as run_mod
    from nanocal.cli import main
    from nanocal.fileio import OWNER_FILE

    real = run_mod.atomic_write_text

    def full(path, *a, **k):
        if Path(path).name != OWNER_FILE:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, *a, **k)

    monkeypatch.setattr(run_mod, "atomic_write_text", full)
    monkeypatch.chdir(tmp_path)
    rc = main(["simulate", "--duration", "1", "--out", "o.csv", "--report-dir", "rep"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and err.startswith("error: no space left on the device ("), err
    assert sorted(p.name for p in tmp_path.iterdir()) == [], sorted(p.name for p in tmp_path.iterdir())
