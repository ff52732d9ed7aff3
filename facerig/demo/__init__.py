"""Building the built-in demo head from material installed packages ship."""
