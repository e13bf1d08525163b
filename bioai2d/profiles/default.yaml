# The default BioAI2 pad (bioai2d.sensor.profile.SensorProfile; these are exactly
# the model's defaults, so a profile of your own only needs what differs).
# Units: mm, s, V, N, Hz; the triboelectric block is SI, as in Supp. Table 2.
version: 1
name: default
description: 100 x 100 mm hairy pad, corner electrodes, uniform film, 24-bit ADC at 10 kHz

pad:
  width: 100.0            # E3 -> E2 (mm)
  height: 100.0           # E3 -> E4 (mm)

# Pad frame (DESIGN.md): origin at E3, x towards E2, y towards E4; channel k is Ek.
electrodes:
  E1: [100.0, 100.0]
  E2: [100.0, 0.0]
  E3: [0.0, 0.0]
  E4: [0.0, 100.0]

film:
  sheet_resistance: 1.0e8 # ohm/sq; the seed: the conductive layer is > 100 MOhm
  nodes: 101              # resistor network (Supp. Fig. 9): nodes per axis
  nonuniformity: null     # uniform; see coffee_ring.yaml for a drop-cast film

adc:
  rate: 10000.0           # Hz; must be at least twice the band's upper edge
  bits: 24
  range: [-2.5, 2.5]      # V
  noise: 1.0e-5           # V rms per channel, input-referred: about R_ex's own Johnson
                          # noise, sqrt(4 k T R_ex rate/2) = 9 uV at 10 kHz
  r_ex: 1.0e6             # input resistance R_ex from each electrode to ground (ohm)

mains: 50                 # Hz (50 or 60)
band: [50.0, 600.0]       # Hz: the seed's bandpass (Supp. Note 5)

hairs:
  pitch: 2.0              # mm, square lattice
  height: 5.0             # mm
  stiffness: 2000.0       # N/m under a fingertip: contact force scale = stiffness * height = 10 N
  area_exponent: 0.5      # contact area S1 = S * (1 - exp(-(F / 10 N) ** 0.5))
  recovery: 0.018         # s: time to bend into contact and to spring back (the inverted U)
  variability: 0.7        # log-normal sigma of the hairs' recovery times
  charge_variability: 0.1 # relative spread of the hairs' tribo-charge
  fire_fraction: 0.5      # a hair fires once bent to this fraction of full contact
  snap: 3.0e-4            # s: release snap, the sigma of the current pulse
  contact_time: 1.5e-3    # s: the skin closes on a bent hair this long before it slips off
  seed: 0

tribo:                    # Supp. Table 2 and Supp. Note 1
  eps_r: 3.0
  eps_r0: 1.0
  d1: 1.0e-4              # m
  sigma: 8.0e-6           # C/m^2
  area: 1.0e-5            # m^2 (S = 10 mm^2)
  c_d: 2.0e-10            # F (200 pF)
  c_e: 1.0e-11            # F (10 pF)
  air_gap: 1.0e-3         # m: contact begins here; C_Air = 0.09 pF << C_Con(S) = 2.7 pF (Supp. Note 1)
