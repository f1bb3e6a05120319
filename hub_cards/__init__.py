"""Model-card templates of the `saivla` policy (shipped as package data: `lerobot_saivla.hub_cards`)."""
