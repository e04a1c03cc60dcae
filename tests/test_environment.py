"""The machine record every training run keeps (graspformer_jax/environment.py): /proc/cpuinfo
parsed by hand-written examples, the start records of a run (fresh, resumed, corrupt) and the
labels a report groups runs by."""

import json

import pytest

from graspformer_jax import environment

EPYC = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 25
model\t\t: 17
model name\t: AMD EPYC
flags\t\t: fpu sse4_2 avx avx2 avx512f avx512bw

processor\t: 1
vendor_id\t: AuthenticAMD
cpu family\t: 25
model\t\t: 17
model name\t: AMD EPYC 9B14
flags\t\t: fpu sse4_2 avx avx2 avx512f avx512bw
"""


def test_cpu_from_cpuinfo_reads_the_first_processor_and_its_widest_vector_unit():
    assert environment.cpu_from_cpuinfo(EPYC) == {
        "model": "AMD EPYC", "vendor": "AuthenticAMD", "family": "25", "model_number": "17",
        "vector": "avx512f"}
    avx2 = EPYC.replace(" avx512f avx512bw", "")
    assert environment.cpu_from_cpuinfo(avx2)["vector"] == "avx2"
    arm = "processor\t: 0\nFeatures\t: fp asimd evtstrm\nCPU part\t: 0xd0c\n"
    assert environment.cpu_from_cpuinfo(arm) == {
        "model": None, "vendor": None, "family": None, "model_number": None, "vector": "asimd"}
    assert environment.cpu_from_cpuinfo("")["vector"] is None


def _machine(model="AMD EPYC", vector="avx512f", jax="0.10.2"):
    return {"cpu": {"model": model, "vendor": "AuthenticAMD", "family": "25",
                    "model_number": "17", "vector": vector},
            "cpu_count": 2, "python": "3.11.7", "backend": "cpu",
            "libraries": {"jax": jax, "numpy": "2.4.6", "opencv-python-headless": "5.1.0.95"},
            "xla_flags": None}


def test_machine_label_names_the_cpu_its_vector_unit_and_the_versions():
    assert environment.machine_label(_machine()) == (
        "AMD EPYC (family 25, model 17, avx512f), 2 cores, cpu; jax 0.10.2, numpy 2.4.6, "
        "opencv 5.1.0.95")
    assert environment.machine_label({}).startswith("unknown CPU, None cores")
    forced = {**_machine(), "xla_flags": "--xla_cpu_max_isa=AVX2"}
    assert environment.machine_label(forced).endswith(
        "opencv 5.1.0.95; XLA_FLAGS=--xla_cpu_max_isa=AVX2")


def test_distinct_machines_ignore_when_and_whether_a_start_resumed():
    a1 = {"started": "t1", "resumed": False, **_machine()}
    a2 = {"started": "t2", "resumed": True, **_machine()}
    b = {"started": "t3", "resumed": True, **_machine(vector="avx2")}
    c = {"started": "t4", "resumed": True, **_machine(jax="0.9.0")}
    assert environment.distinct_machines([a1, a2, b, a2, c]) == [_machine(),
                                                                  _machine(vector="avx2"),
                                                                  _machine(jax="0.9.0")]


def test_machines_by_label_groups_the_runs_that_shared_a_machine():
    a, b = _machine(), _machine(vector="avx2")
    got = environment.machines_by_label({"pretraining": [a], "fold 0": [a, b], "fold 1": [b],
                                         "fold 2": []})
    assert got == {environment.machine_label(a): ["pretraining", "fold 0"],
                   environment.machine_label(b): ["fold 0", "fold 1"]}


def test_record_start_appends_on_resume_restarts_afresh_and_names_a_corrupt_file(tmp_path):
    path = tmp_path / "machines.json"
    assert environment.machines_of(path) == []  # a run from before machines were recorded
    first = environment.record_start(path, resumed=False)
    assert len(first) == 1 and first[0]["resumed"] is False
    here = {k: v for k, v in first[0].items() if k not in environment.START_KEYS}
    assert here == environment.machine_record()
    both = environment.record_start(path, resumed=True)
    assert [s["resumed"] for s in both] == [False, True]
    assert json.loads(path.read_text()) == both
    assert environment.machines_of(path) == [here]
    assert len(environment.record_start(path, resumed=False)) == 1  # a fresh start forgets

    path.write_text("[{")
    with pytest.raises(environment.MachineRecordError, match=r"machines\.json: not a JSON list"):
        environment.record_start(path, resumed=True)
    with pytest.raises(environment.MachineRecordError, match=r"machines\.json: not a JSON list"):
        environment.machines_of(path)
    path.write_text('{"cpu": 1}')
    with pytest.raises(environment.MachineRecordError, match="remove it to resume"):
        environment.record_start(path, resumed=True)
