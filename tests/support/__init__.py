"""Harness code shared by the tests (surveys, servers, clusters); not tests themselves."""
