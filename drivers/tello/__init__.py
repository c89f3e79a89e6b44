"""Tello driver: the djitellopy fleet link (`link`), the Tello SDK wire format (`sdk`), the bus
node (`node`), its watchdog, envelope and guardian. Importing the package imports no djitellopy."""
