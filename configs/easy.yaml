# A strong channel (beta_0 = -30 dB) for smoke tests: missions take a few slots.
ref_gain_db: -30.0
