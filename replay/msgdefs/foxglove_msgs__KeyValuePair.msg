# One metadata entry
string key
string value
