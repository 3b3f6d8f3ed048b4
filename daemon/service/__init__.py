"""The assembled daemon: start-up and shutdown, signals and sd_notify, safety, reloads, the
control socket and its commands (status, params, tuning, reboot)."""
