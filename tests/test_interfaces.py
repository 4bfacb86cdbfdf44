"""The driver interfaces: the checked lifecycle, the fault flag, status words, the old names,
that every driver has what the control loop calls (align_ctrl.loop's protocols), and the
drivers by name: the registry's entry points and each driver's options model."""

import inspect
import subprocess
import sys

import pytest

import align_ctrl.errors
import hw.kortex
import hw.netft_can
import hw.netft_udp
import sim.plant
import sim.world
from align_ctrl import registry
from align_ctrl.config import AlignConfig, ConfigError
from align_ctrl.loop import LoopArm, LoopSensor
from hw.interfaces import (
    Arm,
    DriverError,
    DriverOptions,
    LifecycleState,
    WrenchSensor,
    create_arm,
    create_wrench_sensor,
)
from hw.netft_protocol import status_reason

UNCONF, INACTIVE, ACTIVE, ERROR, FINAL = (
    LifecycleState.UNCONFIGURED,
    LifecycleState.INACTIVE,
    LifecycleState.ACTIVE,
    LifecycleState.ERROR,
    LifecycleState.FINALIZED,
)


class ProbeArm(Arm):
    """Records its callbacks; ``fail[name]`` makes that callback raise the given exception."""

    def __init__(self):
        self.calls: list[str] = []
        self.fail: dict[str, BaseException] = {}

    def _call(self, name):
        self.calls.append(name)
        if name in self.fail:
            raise self.fail.pop(name)

    def on_configure(self):
        self._call("configure")

    def on_activate(self):
        self._call("activate")

    def on_deactivate(self):
        self._call("deactivate")

    def on_cleanup(self):
        self._call("cleanup")

    def read(self):
        raise NotImplementedError

    def write(self, command):
        raise NotImplementedError


class ProbeSensor(WrenchSensor):
    def __init__(self):
        self.calls: list[str] = []

    def on_activate(self):
        self.calls.append("activate")

    def on_deactivate(self):
        self.calls.append("deactivate")

    def read(self):
        return None


# -- transitions -----------------------------------------------------------------------------------


def test_the_lifecycle_runs_each_callback_once_and_asking_twice_is_harmless():
    arm = ProbeArm()
    assert arm.state is UNCONF
    for step, state in [
        (arm.configure, INACTIVE),
        (arm.configure, INACTIVE),
        (arm.activate, ACTIVE),
        (arm.activate, ACTIVE),
        (arm.deactivate, INACTIVE),
        (arm.deactivate, INACTIVE),
        (arm.cleanup, UNCONF),
        (arm.cleanup, UNCONF),
    ]:
        step()
        assert arm.state is state
    assert arm.calls == ["configure", "activate", "deactivate", "cleanup"]
    arm.close()
    arm.close()
    assert arm.state is FINAL
    assert arm.calls == ["configure", "activate", "deactivate", "cleanup"]  # nothing was open


@pytest.mark.parametrize(
    ("prepare", "request_", "state", "fix"),
    [
        ([], "activate", "unconfigured", r"call configure\(\) first"),
        (["configure", "activate"], "configure", "active", r"deactivate\(\) and cleanup\(\)"),
        (["configure", "activate"], "cleanup", "active", r"call deactivate\(\) first"),
        (["configure"], "recover", "inactive", r"only leaves the error state"),
        (["close"], "configure", "finalized", r"closed\): create a new driver"),
        (["close"], "activate", "finalized", r"closed\): create a new driver"),
    ],
)
def test_an_illegal_transition_names_the_state_and_the_fix(prepare, request_, state, fix):
    arm = ProbeArm()
    for name in prepare:
        getattr(arm, name)()
    before, calls = arm.state, list(arm.calls)
    with pytest.raises(DriverError, match=rf"ProbeArm\.{request_}\(\) .* state {state}.*{fix}"):
        getattr(arm, request_)()
    assert arm.state is before  # nothing happened
    assert arm.calls == calls


def test_a_refused_activation_leaves_the_driver_inactive_and_can_be_retried():
    arm = ProbeArm()
    arm.configure()
    arm.fail["activate"] = DriverError("no data after 3 start requests")
    with pytest.raises(DriverError, match="no data"):
        arm.activate()
    assert arm.state is INACTIVE
    assert not arm.faulted
    arm.activate()
    assert arm.state is ACTIVE


def test_an_unexpected_exception_in_a_transition_is_the_error_state():
    arm = ProbeArm()
    arm.configure()
    arm.fail["activate"] = KeyError("actuators")
    with pytest.raises(DriverError, match=r"activate\(\) failed \(KeyError.*state error.*recover"):
        arm.activate()
    assert arm.state is ERROR
    assert arm.faulted
    assert "activate() failed: KeyError" in arm.fault_reason
    with pytest.raises(DriverError, match=r"state error \(activate\(\) failed.*call recover\(\)"):
        arm.activate()
    arm.deactivate()  # stopping is always allowed (a no-op here)
    arm.recover()  # releases what may be half open
    assert arm.state is UNCONF
    assert not arm.faulted
    assert arm.calls[-1] == "cleanup"
    arm.configure()
    arm.activate()
    assert arm.state is ACTIVE


@pytest.mark.parametrize("step", ["deactivate", "cleanup"])
def test_a_failed_release_leaves_the_device_unknown_the_error_state(step):
    arm = ProbeArm()
    arm.configure()
    if step == "deactivate":
        arm.activate()
    arm.fail[step] = DriverError("SetServoingMode refused")
    with pytest.raises(DriverError, match="refused"):
        getattr(arm, step)()
    assert arm.state is ERROR
    assert arm.fault_reason == f"{step}() failed: SetServoingMode refused"


def test_close_deactivates_releases_and_reports_every_failure():
    arm = ProbeArm()
    arm.configure()
    arm.activate()
    arm.fail["deactivate"] = DriverError("mode change refused")
    arm.fail["cleanup"] = OSError("socket")
    with pytest.raises(DriverError, match=r"closing ProbeArm: mode change refused; OSError"):
        arm.close()
    assert arm.calls[-2:] == ["deactivate", "cleanup"]  # the release was still tried
    assert arm.state is FINAL
    arm.close()  # closed stays closed, quietly


def test_close_from_the_error_state_releases():
    arm = ProbeArm()
    arm.configure()
    arm.fail["activate"] = RuntimeError("bug")
    with pytest.raises(DriverError):
        arm.activate()
    arm.close()
    assert arm.calls[-1] == "cleanup"
    assert arm.state is FINAL


def test_the_context_manager_closes():
    with ProbeArm() as arm:
        arm.configure()
        arm.activate()
    assert arm.state is FINAL
    assert arm.calls == ["configure", "activate", "deactivate", "cleanup"]


# -- faults and status words ---------------------------------------------------------------------


def test_a_latched_fault_keeps_its_first_reason_until_the_next_activation():
    arm = ProbeArm()
    assert (arm.faulted, arm.fault_reason) == (False, "")
    arm.configure()
    arm.activate()
    arm._latch_fault("5 Refresh timeouts in a row")
    arm._latch_fault("a later one")
    assert arm.faulted
    assert arm.fault_reason == "5 Refresh timeouts in a row"
    assert arm.state is ACTIVE  # still active: the loop must be able to send its stop
    arm.deactivate()
    assert arm.faulted  # latched until activate()
    arm.activate()
    assert not arm.faulted


def test_describe_has_a_default_and_the_netft_drivers_explain_their_bits():
    assert ProbeSensor().describe(0x80020000) == "status 0x80020000"
    for cls in (hw.netft_udp.NetFTUDP, hw.netft_can.NetFTCAN):
        assert cls.describe(0x80020000) == status_reason(0x80020000)
    udp = hw.netft_udp.NetFTUDP(host="192.0.2.1")
    assert udp.describe(0) == status_reason(0)


# -- the pre-lifecycle names -----------------------------------------------------------------------


def test_the_old_names_are_the_lifecycle():
    arm, sensor = ProbeArm(), ProbeSensor()
    arm.start_servoing()
    sensor.start()
    assert arm.state is sensor.state is ACTIVE
    arm.stop_servoing()
    sensor.stop()
    assert arm.state is sensor.state is INACTIVE
    assert arm.calls == ["configure", "activate", "deactivate"]
    arm.start_servoing()  # already configured: activate only
    assert arm.calls[-1] == "activate"


def test_the_old_start_is_all_or_nothing():
    arm = ProbeArm()
    arm.fail["activate"] = DriverError("the box did not answer")
    with pytest.raises(DriverError, match="did not answer"):
        arm.start_servoing()
    assert arm.state is UNCONF  # what it configured, it released again
    assert arm.calls == ["configure", "activate", "cleanup"]
    arm.configure()
    arm.fail["activate"] = DriverError("again")
    with pytest.raises(DriverError):
        arm.start_servoing()
    assert arm.state is INACTIVE  # configured by the caller: left configured


# -- what the loop needs ---------------------------------------------------------------------------


def _subclasses(cls):
    for sub in cls.__subclasses__():
        yield sub
        yield from _subclasses(sub)


def _members(protocol):
    return {name: value for name, value in vars(protocol).items() if not name.startswith("_")}


DRIVER_MODULES = {m.__name__ for m in (hw.kortex, hw.netft_udp, hw.netft_can, sim.plant)}


@pytest.mark.parametrize(("base", "protocol"), [(Arm, LoopArm), (WrenchSensor, LoopSensor)])
def test_every_driver_has_what_the_loop_calls(base, protocol):
    drivers = {cls for cls in _subclasses(base) if cls.__module__ in DRIVER_MODULES}
    assert len(drivers) >= 2  # kortex + sim, or the two Net F/T + sim
    members = _members(protocol)
    assert {"faulted", "fault_reason", "read"} <= set(members)
    for cls in (base, *drivers):
        for name, member in members.items():
            found = inspect.getattr_static(cls, name, None)  # as declared, nothing evaluated
            if isinstance(member, property):
                assert isinstance(found, property), f"{cls.__name__}.{name} is not a property"
            else:
                assert callable(found), f"{cls.__name__}.{name} is missing"


def test_driver_instances_are_the_loop_protocols():
    from align_ctrl.config import AlignConfig
    from sim.world import build_world

    plant = build_world(AlignConfig()).plant
    assert isinstance(sim.plant.SimArm(plant), LoopArm)
    assert isinstance(sim.plant.SimWrenchSensor(plant), LoopSensor)
    assert isinstance(hw.netft_udp.NetFTUDP(host="192.0.2.1"), LoopSensor)
    can_sensor = hw.netft_can.NetFTCAN(
        interface="virtual", channel="unused", counts_per_force=1, counts_per_torque=1
    )
    assert isinstance(can_sensor, LoopSensor)
    assert isinstance(ProbeArm(), LoopArm)
    assert not isinstance(ProbeSensor(), LoopArm)  # no write(): not an arm for the loop


# -- drivers and worlds by name (align_ctrl.registry, entry points in pyproject.toml) --------------

BUILT_IN = {
    "arm": {"kortex": hw.kortex.KortexArm, "sim": sim.plant.SimArm},
    "sensor": {
        "netft-udp": hw.netft_udp.NetFTUDP,
        "netft-can": hw.netft_can.NetFTCAN,
        "sim": sim.plant.SimWrenchSensor,
    },
}
SIMULATED = {sim.plant.SimArm, sim.plant.SimWrenchSensor}


@pytest.mark.parametrize("kind", sorted(BUILT_IN))
def test_the_registry_finds_every_built_in_driver(kind):
    base = Arm if kind == "arm" else WrenchSensor
    assert set(BUILT_IN[kind]) <= set(registry.names(kind))
    for name, cls in BUILT_IN[kind].items():
        driver = registry.load(kind, name)
        assert driver is cls
        assert issubclass(driver, base)
        assert issubclass(driver.Options, DriverOptions)
        assert registry.simulated(kind, name) is (cls in SIMULATED)


def test_the_registry_finds_the_paper_world():
    assert "paper" in registry.names("world")
    assert registry.load("world", "paper") is sim.world.PaperWorld
    world = sim.world.build_world(AlignConfig())  # the same table
    assert isinstance(world, sim.world.PaperWorld)
    assert isinstance(world.arm, sim.plant.SimArm)


@pytest.mark.parametrize(
    ("make", "kind", "known"),
    [(create_arm, "arm", "kortex, sim"), (create_wrench_sensor, "sensor", "netft-can, netft-udp")],
)
def test_an_unknown_driver_name_lists_the_registered_ones(make, kind, known):
    with pytest.raises(ValueError, match=rf"unknown {kind} driver 'nosuch'; known: .*{known}"):
        make("nosuch")


def test_an_unknown_driver_in_the_configuration_names_the_key_and_the_drivers():
    with pytest.raises(ConfigError) as info:
        AlignConfig().overlay({"hardware.arm": "kortexx"})
    message = str(info.value)
    assert "hardware.arm: " in message
    assert "known: kortex, sim" in message
    assert "Did you mean 'kortex'?" in message
    assert "align_ctrl.arms" in message  # where a new one is declared


def _real_udp(options: dict) -> dict:
    return {
        "hardware.sensor": "netft-udp",
        "hardware.sensor_rpy_deg": [0.0, 0.0, 0.0],
        "hardware.sensor_options": options,
    }


@pytest.mark.parametrize(
    ("overrides", "key", "says"),
    [
        (_real_udp({"hots": "192.0.2.1"}), "hardware.sensor_options.hots", "its options: host,"),
        (_real_udp({}), "hardware.sensor_options.host", "required by the sensor driver"),
        (
            _real_udp({"host": "192.0.2.1", "rdt_port": "49152"}),
            "hardware.sensor_options.rdt_port",
            "must be a port number",
        ),
        (
            _real_udp({"host": "192.0.2.1", "buffered": 1}),  # strict: 1 is not true
            "hardware.sensor_options.buffered",
            "True or False",
        ),
        (
            {"hardware.sensor": "netft-can", "hardware.emulate_sensor": True}
            | {"hardware.sensor_options": {"mode": "medium"}},
            "hardware.sensor_options.mode",
            "'short' or 'long'",
        ),
        ({"hardware.arm_options": {"ip": "192.0.2.1"}}, "hardware.arm_options.ip", "takes no"),
        (
            {"hardware.arm": "kortex", "hardware.arm_options": {"ip": "192.0.2"}}
            | _real_udp({"host": "192.0.2.1"}),
            "hardware.arm_options.ip",
            "give the arm's IP address",
        ),
    ],
)
def test_a_bad_option_is_a_config_error_naming_the_key(overrides, key, says):
    with pytest.raises(ConfigError) as info:
        AlignConfig().overlay(overrides)
    line = next(line for line in str(info.value).splitlines() if key + ":" in line)
    assert says in line


def test_options_a_device_emulator_gives_may_be_left_out():
    config = AlignConfig().overlay(
        {"hardware.sensor": "netft-udp", "hardware.emulate_sensor": True}
        | {"hardware.sensor_options": {"receive_timeout_s": 0.5}}
    )
    assert config.hardware.sensor_options == {"receive_timeout_s": 0.5}  # as written


@pytest.mark.parametrize("kind", sorted(BUILT_IN))
def test_each_option_has_one_default_in_the_options_model(kind):
    """The constructor takes the configuration's options as **options (the model fills the
    defaults); its own keywords are the arguments configuration cannot give (clock, bus)."""
    for name in BUILT_IN[kind]:
        driver = registry.load(kind, name)
        parameters = inspect.signature(driver.__init__).parameters.values()
        own = {p.name for p in parameters if p.kind is p.KEYWORD_ONLY}
        assert not own & set(driver.Options.model_fields), name
        assert own <= {"clock", "bus"}, name
    udp = hw.netft_udp.NetFTUDP(host="192.0.2.1")
    assert udp.rdt_port == hw.netft_udp.NetFTUDPOptions.model_fields["rdt_port"].default


def test_loading_the_kortex_options_does_not_import_kortex_api():
    code = (
        "import sys; from align_ctrl import registry; registry.load('arm', 'kortex').Options;"
        " assert 'kortex_api' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_driver_error_lives_in_align_ctrl_and_hw_re_exports_it():
    assert DriverError is align_ctrl.errors.DriverError
