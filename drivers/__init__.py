"""Device drivers: one sub-package per device, a pure codec plus a thin transport chosen by URL.

``mnav`` (Crossbow MNAV100CA INS/GPS), ``encoder`` (HEDS-5500 quadrature encoders: evdev,
sysfs counters, sampled lines), ``pwm`` (Pololu Maestro, Lynxmotion SSC-32, the MNAV's servo
packets; the actuator map), ``radio`` (the modem's MAVLink framing and signing, tlogs, link
statistics); ``transport`` opens a port by URL (serial, pty, udp, sim, replay, evdev).
"""
