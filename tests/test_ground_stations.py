"""What a ground station makes of a robot: QGroundControl picks its firmware plugin from the
HEARTBEAT's autopilot and vehicle type alone, and shows ``custom_mode`` by that plugin's mode
names; MAVProxy (pymavlink) names the mode the same way. Checked on the robot's own frames,
encoded by its codec and decoded by pymavlink's parser."""

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

from firmware_py import __version__
from firmware_py.drivers.radio.mavlink import MavCodec
from firmware_py.onboard.link import commands, telemetry
from firmware_py.onboard.modes import MODES

# QGroundControl's choice (src/FirmwarePlugin/APM/APMFirmwarePluginFactory.cc,
# firmwarePluginForAutopilot): ArduPilot's Rover plugin for these types under this autopilot;
# PX4's under MAV_AUTOPILOT_PX4; otherwise the generic plugin, which has no mode names
QGC_ROVER_TYPES = {mav2.MAV_TYPE_GROUND_ROVER, mav2.MAV_TYPE_SURFACE_BOAT}
# ArduRoverFirmwarePlugin's modes (their numbers: ArduPilot Rover's mode enum)
QGC_ROVER_MODES = {0: "Manual", 1: "Acro", 3: "Steering", 4: "Hold", 5: "Loiter", 6: "Follow", 7: "Simple",
                   10: "Auto", 11: "RTL", 12: "Smart RTL", 15: "Guided", 16: "Initializing"}


def qgc_plugin(hb) -> str:
    if hb.autopilot == mav2.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type in QGC_ROVER_TYPES:
        return "ArduRoverFirmwarePlugin"
    if hb.autopilot == mav2.MAV_AUTOPILOT_PX4:
        return "PX4FirmwarePlugin"
    return "FirmwarePlugin (generic)"


def on_the_wire(msg):
    """``msg`` as the robot sends it, as a ground station's pymavlink decodes it."""
    frame = MavCodec(2).encode(msg)
    parser = mav2.MAVLink(None)
    parser.robust_parsing = True
    return parser.parse_buffer(frame)[0]


ROVERS_OWN = sorted(m for m in MODES if m != "commission")      # commissioning has no Rover mode


@pytest.mark.parametrize("mode", ROVERS_OWN)
def test_qgroundcontrol_sees_an_ardupilot_rover_and_names_its_mode(mode):
    hb = on_the_wire(telemetry.heartbeat(telemetry.Status(1_000_000, mode, True, mav2.MAV_STATE_ACTIVE)))
    assert qgc_plugin(hb) == "ArduRoverFirmwarePlugin"
    assert hb.base_mode & mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED
    rover_name = MODES[mode].rover_name
    assert QGC_ROVER_MODES[hb.custom_mode].upper() == rover_name
    assert mavutil.mode_string_v10(hb) == rover_name                    # MAVProxy's name for it
    assert mavutil.mode_mapping_byname(hb.type)[rover_name] == hb.custom_mode   # and the number it sets


def test_commissioning_is_a_number_no_ground_station_takes_for_a_rover_mode():
    """Rover has no commissioning mode: its number is clear of every Rover mode's, so QGC and
    MAVProxy show it as unknown rather than as another mode (the robot's STATUSTEXT names it)."""
    hb = on_the_wire(telemetry.heartbeat(telemetry.Status(1_000_000, "commission", True, mav2.MAV_STATE_ACTIVE)))
    assert qgc_plugin(hb) == "ArduRoverFirmwarePlugin"
    assert hb.custom_mode == MODES["commission"].rover_number
    assert hb.custom_mode not in QGC_ROVER_MODES
    assert hb.custom_mode not in mavutil.mode_mapping_byname(hb.type).values()


def test_the_generic_heartbeat_of_before_would_get_no_mode_names():
    """The check can fail: QGC would pick its generic plugin for MAV_AUTOPILOT_GENERIC."""
    hb = on_the_wire(mav2.MAVLink_heartbeat_message(mav2.MAV_TYPE_GROUND_ROVER, mav2.MAV_AUTOPILOT_GENERIC,
                                                    mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 4, 3))
    assert qgc_plugin(hb) == "FirmwarePlugin (generic)"


def test_autopilot_version_says_mavlink2_float_parameters_no_ftp_and_the_package_version():
    v = on_the_wire(commands.autopilot_version())
    assert v.capabilities & mav2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert v.capabilities & mav2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    assert not v.capabilities & mav2.MAV_PROTOCOL_CAPABILITY_FTP       # parameters by PARAM_REQUEST_LIST
    assert v.capabilities & mav2.MAV_PROTOCOL_CAPABILITY_MISSION_INT   # the leader's route, as a Rover's mission
    sw = v.flight_sw_version
    assert f"{sw >> 24}.{sw >> 16 & 0xFF}.{sw >> 8 & 0xFF}" == __version__
    assert sw & 0xFF == mav2.FIRMWARE_VERSION_TYPE_OFFICIAL
