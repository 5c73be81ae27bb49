"""RL on the learned state (paper section "Experiments"): DAPG for ManiSkill tasks, BCQ / IQL /
IRIS for the robomimic tasks, all on vectors [z, proprio] from a `SceneEncoder`."""
