"""CAN side of the pure core: J1939 identifiers, the DBC contract and frame decoding.

Named ``canbus`` so that it never shadows python-can's ``can`` package.
"""
