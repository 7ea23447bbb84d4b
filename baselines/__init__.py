"""Reference and baseline policies (installed as maicbf_env.baselines)."""
