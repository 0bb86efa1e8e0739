"""The pure algorithm of Creature Features (Seol, O'Sullivan, Lee, SCA 2013).

No sockets, no clocks, no devices: functions of arrays and files only.
"""
