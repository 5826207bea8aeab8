"""Stand-ins for the hardware, for dry runs and tests: nothing here talks to a real device.

``ability_hand`` (a virtual PSYONIC Ability Hand on a pseudo-terminal), ``ur`` (a virtual UR5e
controller in its own process), ``camera`` (recorded frames for RealSenseCamera), ``drive`` (the
simulated task they all play) and ``devices`` (all of them for a ``virtual: true`` scenario).
"""
