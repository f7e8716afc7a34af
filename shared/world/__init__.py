"""The world and tick accounting: NetLogo geometry (`geometry`), one round of ticks (`rollout`)."""
