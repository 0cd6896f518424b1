"""Registration: frame poses from navigation, ICP, or both (methods 1–4), in segments."""
