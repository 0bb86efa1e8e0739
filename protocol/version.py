"""Protocol version.

Bumped only for breaking changes (a field removed or retyped, a name reused). Adding a field with
a default is not breaking. Readers refuse frames and recordings from a newer major version.
"""

PROTOCOL_VERSION: int = 1
