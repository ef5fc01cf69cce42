"""Engineering units at the edges, SI inside (docs/model.md section 1).

Every user-facing name carries its unit (``volume_L``, ``precharge_bar``); the model works in SI. These
constants convert: ``value_SI = value_eng * FACTOR`` and back by division.
"""

import math

BAR = 1.0e5  # Pa
LITRE = 1.0e-3  # m^3
MM = 1.0e-3  # m
KMH = 1.0 / 3.6  # m/s
DEG = math.pi / 180.0  # rad
TONNE = 1.0e3  # kg
KN = 1.0e3  # N

P_ATM = 1.01325e5  # Pa, absolute pressure of the vented side: hydraulic pressures are gauge
GRAVITY = 9.81  # m/s^2, the seed's 17 t x 9.81 = 166.77 kN
CELSIUS_0 = 273.15  # K
