"""Helpers shared by the tests: the installed command run as a user runs it (`cli`), served policies and their
noted actions (`served`), Ray clusters on loopback (`ray`), the smoke recipe (`reproduce`), tiny models
(`tiny_models`), and two test servers run as scripts in other environments (`openpi_test_server.py`,
`vlaeval_test_server.py`)."""
