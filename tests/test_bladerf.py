"""runtime/backends/bladerf.py: the two-radio ranger end to end against fake radios that
synthesize the tag's reply at the reader and, per hop, at the hopper (a tag at a known round
trip: exp(-j2πfd/c) plus a multipath tap, leakage and noise); the §6.1 repeats; calibration;
the error when libbladeRF's binding is missing. No JAX, no hardware."""

import importlib.util
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from hw_fakes import FakeBladeRFBinding

from rfusion_jax.config import load_config
from rfusion_jax.geometry import antenna_positions
from rfusion_jax.radio.gen2 import LinkParams, bits_from_hex
from rfusion_jax.radio.ranging import C_M_S
from rfusion_jax.radio.tag_sim import SimTag, modulation, noise_std, receive
from rfusion_jax.runtime.backends.bladerf import BladeRFRanger
from rfusion_jax.runtime.backends.bladerf_io import BladeRFPair
from rfusion_jax.sensors.rf import round_trip_m

CFG = load_config()
FS = 2e6
LINK = LinkParams(powerup_s=1e-4)
EPC = "E280116060000208 4A1B2C3D"
TAG_M = np.array([0.55, 0.05, 0.02])


class Pose:
    """The arm's pose, and the true round trip to TAG_M from it."""

    def __init__(self, pos, yaw):
        self.pos, self.yaw = np.asarray(pos, np.float64), float(yaw)

    def __call__(self):
        return self.pos, self.yaw

    def round_trip_m(self) -> float:
        tx, rx = antenna_positions(self.pos, np.float64(self.yaw), CFG.tool)
        return float(round_trip_m(TAG_M, tx, rx))


class FakeRadios:
    """Reader and hopper with a simulated tag: the reader hears its own transmit leakage plus
    the tag's modulation; the hopper, at the current hop f, hears a static leakage plus the
    modulation through exp(-j2πf(d + cable)/c)(1 + a exp(jφ - j2πf e/c)), skewed by up to
    ``hopper_margin`` samples, and (``lo_random``) a random LO phase per retune."""

    acks_in_time = True

    def __init__(self, pose, *, reader_snr_db=20.0, hop_snr_db=12.0, cable_m=0.9,
                 lo_random=False, blf_error=0.03, seed=0):  # fmt: skip
        self.pose, self.rng = pose, np.random.default_rng(seed)
        self.sample_rate_hz, self.hopper_margin = FS, 24
        self.tag = SimTag(bits_from_hex(EPC), self.rng, blf_error)
        self.reader_snr_db, self.hop_snr_db = reader_snr_db, hop_snr_db
        self.cable_m, self.lo_random = cable_m, lo_random
        self.f, self.lo, self.tunes, self.exchanges = None, 0.0, 0, 0

    def tune_hopper(self, freq_hz):
        self.f, self.tunes = freq_hz, self.tunes + 1
        self.lo = self.rng.uniform(0, 2 * np.pi) if self.lo_random else 0.0

    def exchange(self, reader_tx):
        self.exchanges += 1
        n, mg = len(reader_tx), self.hopper_margin
        replies = self.tag.hear(np.abs(reader_tx), FS)
        blf = replies[0].blf_hz if replies else LINK.blf_hz
        g_r = 0.02 * np.exp(0.4j)
        m = modulation(replies, n, FS)
        r = receive(m, g_r, reader_tx, noise_std(g_r, self.reader_snr_db, FS, blf), self.rng)
        f = self.f if self.f is not None else 1e9
        d = self.pose.round_trip_m() + self.cable_m
        k = 2 * np.pi * f / C_M_S
        g_h = 0.01 * np.exp(1j * (self.lo - k * d)) * (1 + 0.03 * np.exp(1j * (1.0 - k * 1.2)))
        leak = 0.5 * np.exp(1j * (self.lo - k * (0.15 + self.cable_m)))
        skew = int(self.rng.integers(-mg, mg + 1))
        mh = modulation(replies, n + 2 * mg, FS, first_sample=skew - mg)
        std = noise_std(0.01, self.hop_snr_db, FS, blf)
        return r, receive(mh, g_h, leak, std, self.rng)

    def close(self):
        pass


def _ranger(fake, **kw):
    return BladeRFRanger(CFG, fake.pose, sample_rate_hz=FS, epc=EPC, link=LINK,
                         device_factory=lambda **_: fake, **kw)  # fmt: skip


@pytest.mark.parametrize("seed", [0, 1])
def test_measure_recovers_the_round_trip_and_reads_the_epc(seed):
    pose = Pose([0.5, 0.0, 0.45], 0.3)
    fake = FakeRadios(pose, seed=seed)
    ranger = _ranger(fake, calibration_m=fake.cable_m)
    m = ranger.measure()
    truth = pose.round_trip_m()
    print(f"\nround trip {truth:.4f} m, measured {float(m.range_m):.4f} m, SNR {m.snr_db:.1f} dB")
    assert m.valid and abs(float(m.range_m) - truth) < 0.02
    assert m.snr_db > CFG.rf.snr_threshold_db and m.channels.shape == (len(CFG.rf.hops_mhz),)
    np.testing.assert_array_equal(ranger.last_epc, bits_from_hex(EPC))
    tx, _ = antenna_positions(pose.pos, np.float64(pose.yaw), CFG.tool)
    np.testing.assert_allclose(m.tx_m, tx, atol=1e-6)
    assert fake.tunes == len(CFG.rf.hops_mhz)  # one sweep was good enough: no repeat
    # without the cable offset the range is off by it: the test can fail
    assert abs(float(_ranger(FakeRadios(pose, seed=seed)).measure().range_m) - truth) > 0.5


def test_calibrate_then_measure_elsewhere_with_random_lo_phases():
    pose = Pose([0.5, 0.0, 0.45], 0.3)
    fake = FakeRadios(pose, lo_random=True, seed=3)
    ranger = _ranger(fake, phase_ref="leakage")
    offset = ranger.calibrate(pose.round_trip_m(), n=2)
    pose.pos, pose.yaw = np.array([0.62, 0.1, 0.5]), -0.4
    m = ranger.measure()
    err = float(m.range_m) - pose.round_trip_m()
    print(f"\ncalibration {offset:.3f} m; error after moving {err:+.4f} m")
    assert m.valid and abs(float(m.range_m) - pose.round_trip_m()) < 0.02
    # random LO phases without the leakage reference: no usable phase slope
    plain = _ranger(FakeRadios(pose, lo_random=True, seed=3), calibration_m=offset).measure()
    assert abs(float(plain.range_m) - pose.round_trip_m()) > 0.02


def test_a_reply_too_weak_to_decode_is_invalid():  # e.g. a polarization-killed link
    pose = Pose([0.5, 0.0, 0.45], 0.3)
    fake = FakeRadios(pose, reader_snr_db=-15.0, hop_snr_db=-15.0)
    m = _ranger(fake, calibration_m=fake.cable_m).measure()
    assert not m.valid and np.isfinite(m.range_m) and m.snr_db < CFG.rf.snr_threshold_db


def test_weak_hopper_sweeps_are_repeated_then_the_robot_moves_on():
    pose = Pose([0.5, 0.0, 0.45], 0.3)
    fake = FakeRadios(pose, hop_snr_db=-6.0)  # the reader decodes, the hops stay below 3 dB
    m = _ranger(fake, calibration_m=fake.cable_m).measure()
    assert not m.valid and np.isfinite(m.range_m)
    assert fake.tunes == (CFG.rf.max_repeats + 1) * len(CFG.rf.hops_mhz)


def test_missing_binding_says_how_to_install():
    if importlib.util.find_spec("bladerf") is not None:
        pytest.skip("libbladeRF's binding is installed here")
    with pytest.raises(ImportError, match="not on PyPI"):
        BladeRFRanger(CFG, Pose([0.5, 0, 0.45], 0.0))


def test_imports_no_jax():
    code = (
        "import sys; import rfusion_jax.runtime.backends.bladerf, rfusion_jax.radio.tag_sim; "
        "assert 'jax' not in sys.modules, sorted(m for m in sys.modules if 'jax' in m)[:5]"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_bladerf_pair_drives_the_binding_and_aligns_on_leakage(monkeypatch):
    binding = FakeBladeRFBinding()
    monkeypatch.setitem(sys.modules, "bladerf", SimpleNamespace(_bladerf=binding))

    with pytest.raises(ValueError, match="aaa"):  # the roles must be named
        BladeRFPair(None, None, FS, 910e6, np.array([950e6]), 30, 30)
    pair = BladeRFPair("aaa", "bbb", FS, 910e6, np.array([950e6]), 30, 20, hopper_margin_s=2e-5)
    reader = binding.boards["*:serial=aaa"]
    names = [c[0] for c in reader.calls]
    assert {"set_clock_output", "set_sample_rate", "set_gain_mode", "enable_module"} <= set(names)
    assert ("set_clock_select", (1,), {}) in binding.boards["*:serial=bbb"].calls
    tx = np.zeros(400, np.complex64)
    tx[100:130] = 0.8  # an ASK edge pattern to align on
    tx[200:210] = 0.3j
    rx, hop = pair.exchange(tx)
    np.testing.assert_allclose(rx, 0.5 * tx, atol=2e-3)  # aligned despite the RX skew
    assert len(hop) == len(tx) + 2 * pair.hopper_margin
    pair.tune_hopper(977e6)
    assert binding.boards["*:serial=bbb"].calls[-1][:2] == ("set_frequency", (1, 977000000))


def test_the_binding_fake_is_strict_and_an_old_binding_says_what_to_update(monkeypatch):
    binding = FakeBladeRFBinding()
    monkeypatch.setitem(sys.modules, "bladerf", SimpleNamespace(_bladerf=binding))
    board = binding.BladeRF(device_identifier="*:serial=aaa")
    with pytest.raises(AttributeError):
        board.set_clock_source(True)  # not a name of Nuand's binding
    with pytest.raises(TypeError):
        board.sync_config(0, 1)  # the binding's signature has six arguments
    del binding.BladeRF.set_clock_output  # a binding from before the clock-output call
    with pytest.raises(RuntimeError, match="set_clock_output / set_clock_select"):
        BladeRFPair("aaa", "bbb", FS, 910e6, np.array([950e6]), 30, 20)


@pytest.mark.parametrize("acks_in_time", [True, False])
def test_without_acks_in_time_the_rn16_alone_starts_the_sweep(acks_in_time):
    """The bench's path (``BladeRFPair.acks_in_time`` is False): no ACK is sent, no EPC is
    read back, and the Select's mask alone keeps the replies to the target's."""
    pose = Pose([0.5, 0.0, 0.45], 0.3)
    fake = FakeRadios(pose, seed=4)
    fake.acks_in_time = acks_in_time
    ranger = _ranger(fake, calibration_m=fake.cable_m)
    assert ranger.read_epc is acks_in_time
    m = ranger.measure()
    assert m.valid and abs(float(m.range_m) - pose.round_trip_m()) < 0.02
    hops = len(CFG.rf.hops_mhz)
    assert fake.exchanges == hops + (2 if acks_in_time else 1)  # the inventory, with its ACK
    if acks_in_time:
        np.testing.assert_array_equal(ranger.last_epc, bits_from_hex(EPC))
    else:
        assert ranger.last_epc is None


def test_a_ranger_on_the_pair_reads_no_epc_and_releases_both_boards(monkeypatch):
    binding = FakeBladeRFBinding()
    monkeypatch.setitem(sys.modules, "bladerf", SimpleNamespace(_bladerf=binding))
    pose = Pose([0.5, 0.0, 0.45], 0.3)
    ranger = BladeRFRanger(CFG, pose, "aaa", "bbb", sample_rate_hz=FS, epc=EPC, link=LINK)
    assert ranger.read_epc is False  # BladeRFPair cannot ACK within T2 over USB
    m = ranger.measure()  # the boards only hear their own leakage: no tag decodes
    assert not m.valid and np.isfinite(m.range_m)
    ranger.close()
    for board in binding.boards.values():
        assert board.closed and ("enable_module", (0, False), {}) in board.calls
