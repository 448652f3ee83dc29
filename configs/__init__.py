"""Run configurations: each module's ``get_config(arg)`` returns a ConfigDict."""
