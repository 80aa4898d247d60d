"""Labellers: scripted teachers (B-Pref) and vision-language models."""
