# Default EnvConfig: Table I of the paper plus documented choices (docs/model.md).
# Every key is an EnvConfig field; unknown keys are errors. Units are in the names.
num_users: 5  # N, ground users; allowed [1, 64]
num_channels: 3  # M, orthogonal channels shared by NOMA; allowed [1, 16]
area_size_m: 200.0  # L, side of the square area [0, L] x [0, L]; allowed [1, 100000]
uav_height_m: 100.0  # H, fixed UAV altitude (at least d_0 = 1 m); allowed [1, 10000]
uav_start_xy_m: [0.0, 0.0]  # UAV start (base station), inside the area; allowed [0, 100000]
max_speed_mps: 10.0  # V_max, UAV horizontal speed limit; allowed [0, 1000]
slot_s: 1.0  # t_slot, length of one time slot; allowed [0.001, 1000]
max_time_s: 100.0  # T_max, mission time limit (truncation; at least one slot); allowed [0.001, 1e+06]
bandwidth_hz: 5000000.0  # B, bandwidth of each channel; allowed [1, 1e+10]
max_power_w: 5.0  # P_max, user transmit power limit; allowed [1e-06, 1000]
ref_gain_db: -40.0  # beta_0, channel power gain at d_0 = 1 m; allowed [-200, 0]
path_loss_exponent: 2.0  # alpha, path-loss exponent (paper: 2..6); allowed [2, 6]
rician_k: 10.0  # K, Rician factor (linear); allowed [0, 1e+12]
noise_power_w: 5.0e-08  # sigma^2, total noise power per channel; allowed [1e-20, 1]
data_bits: 100000000.0  # U, data each user must upload; allowed [1, 1e+15]
quality_weights: [-0.0815, 10.7192, -0.7957, 1.0918]  # omega_1..omega_4 of Q(eta), eq. (2); Q must be finite, |Q| <= 1000, on [eta_min, 1]; allowed [-1000, 1000]
enc_cycles: 650000.0  # W_e, encoder workload in CPU cycles; allowed [0, 1e+12]
dec_cycles: 3250000.0  # W_d, decoder workload in CPU cycles; allowed [0, 1e+12]
enc_coeff: 1.0e-26  # epsilon_e, encoder energy coefficient (J/(cycle Hz^2)); allowed [0, 1e-20]
dec_coeff: 1.0e-26  # epsilon_d, decoder energy coefficient (J/(cycle Hz^2)); allowed [0, 1e-20]
latent_size: 512  # K (script), size of the latent space; allowed [1, 1000000]
enc_freq_hz: 100000000.0  # f_e, encoder computing frequency; allowed [0, 1e+11]
dec_freq_hz: 100000000.0  # f_d, decoder computing frequency; allowed [0, 1e+11]
eta_min: 0.05  # smallest model scale the action maps to (eta in [eta_min, 1]); allowed [1e-06, 1]
quality_weight: 0.5  # lambda, importance of Q against energy, eq. (11); allowed [0, 1]
time_penalty_per_s: 1.0  # r_time per second of mission; allowed [0, 1e+06]
fail_penalty: -100.0  # r_fail when T_max is reached with data left, eq. (16); allowed [-1e+09, 0]
out_of_area_penalty: -10.0  # r_penalty when a move would leave the area, eq. (19); allowed [-1e+09, 0]
placement_seed: 0  # seed of the fixed user placement (when user_positions_m is not given); allowed [0, 9223372036854775807]
user_positions_m: null  # explicit user positions [[x, y], ...] inside the area; None draws them from placement_seed; allowed [0, 100000]
randomize_users: false  # re-draw user positions at every reset (adds them to observations); allowed any value
observe_user_positions: false  # add user positions x/L, y/L to the continuous observations; allowed any value
observe_time: false  # add elapsed time t/T_max to every observation; allowed any value
channel_action: multidiscrete  # channel agent action form; allowed one of 'multidiscrete', 'joint'
utility_reward: per_bit  # r_u form: 'per_bit' (sums to U-hat) or 'per_slot' (literal eq. 14); allowed one of 'per_bit', 'per_slot'
cnr_obs_range_db: [-40.0, 10.0]  # CNR relative to the overhead LoS CNR, in dB, that maps to observation [-1, 1] (high - low >= 1 dB); allowed [-300, 300]
