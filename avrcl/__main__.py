from avrcl.cli import console_main

console_main()
