"""Device emulators: programs that speak a device's wire protocol on a pseudo-terminal.

They let the real drivers be tested, and a whole rig be recorded, without the hardware, with
faults injected on purpose (corrupted and dropped bytes, stalls, unplug and replug).
"""
