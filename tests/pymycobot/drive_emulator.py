"""Drives a MyCobot 280 (here: `gaze emulate mycobot`) with pymycobot 4.0.7, the vendor's
client, and prints what each call returned and how long it took, as JSON lines.

Run by tests/hardware/mycobot_pymycobot.rs:  python drive_emulator.py PORT
"""
import json
import sys
import time

from pymycobot import MyCobot280


def main(port):
    mc = MyCobot280(port, 115200)  # sleeps 1.5 s after opening, for the Arduino board

    def call(name, f):
        t = time.monotonic()
        r = f()
        print(json.dumps({"call": name, "ret": r, "s": time.monotonic() - t}), flush=True)
        return r

    call("get_system_version", mc.get_system_version)
    call("get_modify_version", mc.get_modify_version)
    call("get_basic_version", mc.get_basic_version)
    call("power_on", mc.power_on)
    call("is_power_on", mc.is_power_on)
    call("set_fresh_mode", lambda: mc.set_fresh_mode(1))
    call("set_color", lambda: mc.set_color(0, 0, 255))
    call("get_angles_start", mc.get_angles)
    # The pose of issue 16: its frames hold `fe fe` inside the payload.
    call("send_angles", lambda: mc.send_angles([-2.58, 30, -10, -5, 0, 0], 100))
    deadline = time.monotonic() + 10
    while mc.is_moving() == 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    call("get_angles_after_send_angles", mc.get_angles)
    call("send_angle", lambda: mc.send_angle(1, 12.5, 100))
    deadline = time.monotonic() + 10
    while mc.is_moving() == 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    call("get_angles_after_send_angle", mc.get_angles)
    call("get_encoder", lambda: mc.get_encoder(1))
    call("get_encoders", mc.get_encoders)
    call("get_coords", mc.get_coords)
    call("send_coords", lambda: mc.send_coords([150.0, 0.0, 200.0, 0.0, 0.0, 0.0], 50, 0))
    call("is_in_position", lambda: mc.is_in_position([12.5, 30, -10, -5, 0, 0], 0))
    call("get_error_information", mc.get_error_information)
    call("stop", mc.stop)
    call("release_all_servos_undamped", lambda: mc.release_all_servos(1))
    call("release_all_servos", mc.release_all_servos)
    call("focus_all_servos", mc.focus_all_servos)
    call("power_off", mc.power_off)
    call("is_power_on_after_off", mc.is_power_on)


if __name__ == "__main__":
    main(sys.argv[1])
