# The paper's literal values where it states them (Table I and Sec. V), read literally.
# With these the mission cannot finish within T_max: see docs/model.md, "Channel gain and noise".
num_users: 5
num_channels: 3
area_size_m: 200.0
bandwidth_hz: 5.0e+6
max_power_w: 5.0
max_speed_mps: 10.0
# 28 GHz free-space gain at 1 m: 20 log10(c / (4 pi f)) = -61.4 dB.
ref_gain_db: -61.4
path_loss_exponent: 2.0
# sigma^2 read as a power spectral density (W/Hz) times B = 5 MHz: 0.25 W of noise.
noise_power_w: 0.25
max_time_s: 100.0
data_bits: 100.0e+6
