"""The CAN link, both ends (hw_config/ballbot.dbc is the wire format's source of truth).

crc (CRC-8 SAE J1850) · e2e (AUTOSAR E2E profile-1 classification) · codec (DBC →
precompiled struct codec) · bus (python-can bus factory) · constants (enums, fault bits).
"""
