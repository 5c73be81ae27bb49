"""RL on the learned state (paper section "Experiments"): DAPG for ManiSkill tasks, BCQ / IQL /
IRIS for the robomimic tasks, all on vectors [z, proprio] from a `SceneEncoder`.

- `algorithms`: the registry (name -> config, how a seed trains, how a policy loads back);
- `bcq`, `iql`, `iris`, `dapg`: one algorithm each; `nets`: their shared MLPs, Adam, Polyak;
- `offline`, `offline_data`: the offline loop and its transitions; `state`: observation ->
  standardised [z, proprio];
- `encoders`: the scene encoders an RL config names (lowdim, frozen, fine-tuned, GSRL);
- `latent_env`: a simulator observed through an encoder, and success-rate evaluation;
- `runner`: `qsgf train-rl` and `qsgf eval` over seeds; `toy`: small problems with known answers.
"""
