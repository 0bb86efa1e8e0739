"""Offline visualisation (matplotlib, headless): contact sheets of creatures."""
