"""Device and precision choice without a GPU (issue 11): what `auto` resolves to on CUDA
machines of each generation, and the errors for devices that are not there. CUDA's
presence and capability are monkeypatched; nothing here runs a kernel on a GPU."""
import pytest
import torch

from minivitrl.errors import ConfigError
from minivitrl.utils import bf16_supported, pick_device, resolve_precision


@pytest.fixture
def fake_cuda(monkeypatch):
    """A machine with `count` GPUs of compute capability `major`.x."""
    def install(count=1, major=8):
        monkeypatch.setattr(torch.cuda, "is_available", lambda: count > 0)
        monkeypatch.setattr(torch.cuda, "device_count", lambda: count)
        monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: (major, 0))
    return install


def test_auto_takes_cuda_when_present_else_cpu(fake_cuda):
    fake_cuda(count=0)
    assert pick_device("auto") == torch.device("cpu")
    fake_cuda(count=2)
    assert pick_device("auto") == torch.device("cuda")
    assert pick_device("cuda:1") == torch.device("cuda", 1)
    assert pick_device("cpu") == torch.device("cpu")


@pytest.mark.parametrize("count, device, must_name", [
    (0, "cuda", ["'cuda'", "no CUDA GPU", "valid here: cpu, auto"]),
    (0, "cuda:0", ["'cuda:0'", "valid here: cpu, auto"]),
    (2, "cuda:2", ["'cuda:2'", "does not exist", "cuda:0..cuda:1"]),
    (1, "gpu", ["unknown device", "'gpu'", "auto, cpu, cuda, cuda:N"]),
    (1, "cuda:x", ["unknown device", "'cuda:x'"]),
])
def test_missing_or_unknown_devices_are_config_errors(fake_cuda, count, device, must_name):
    fake_cuda(count=count)
    with pytest.raises(ConfigError) as err:
        pick_device(device)
    for text in must_name:
        assert text in str(err.value)


@pytest.mark.parametrize("major, want", [(7, "fp32"), (8, "bf16"), (9, "bf16")])
def test_auto_precision_on_cuda_follows_the_compute_capability(fake_cuda, major, want):
    """bf16 is native from Ampere (8.x) on; on a Volta/Turing card it is emulated, so `auto`
    keeps fp32 there even for an encoder that prefers bf16."""
    fake_cuda(major=major)
    cuda = torch.device("cuda")
    assert bf16_supported(cuda) == (want == "bf16")
    assert resolve_precision("auto", cuda, prefers_bf16=True) == want
    assert resolve_precision("auto", cuda, prefers_bf16=False) == "fp32"
    assert resolve_precision("bf16", cuda, prefers_bf16=False) == "bf16"  # asked for: obeyed
    assert resolve_precision("fp32", cuda, prefers_bf16=True) == "fp32"


def test_cuda_without_a_gpu_has_no_native_bf16(fake_cuda):
    fake_cuda(count=0)
    assert not bf16_supported(torch.device("cuda"))


@pytest.mark.parametrize("amx, avx512_bf16", [(False, False), (True, False), (False, True)])
def test_cpu_bf16_needs_amx_or_avx512_bf16(monkeypatch, amx, avx512_bf16):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16, raising=False)
    native = amx or avx512_bf16
    assert bf16_supported(torch.device("cpu")) == native
    assert resolve_precision("auto", torch.device("cpu"), True) == ("bf16" if native else "fp32")


def test_unknown_precision_names_the_valid_ones():
    with pytest.raises(ValueError, match="'fp16'.*auto, fp32, bf16"):
        resolve_precision("fp16", torch.device("cpu"), True)
