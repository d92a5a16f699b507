# Switched off.
name: none
