<?xml version="1.0" encoding="UTF-8"?>
<!-- cranio Java binding: org.cranio classes over the C ABI through JNI (libcranio_jni, built by
     cpp_runtime's CMake from src/main/native). No dependencies: the jar only needs the native libraries.
     tests/test_java_binding.py builds this, then runs src/test/java's driver against the Python runtime. -->
<project xmlns="http://maven.apache.org/POM/4.0.0" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"
         xsi:schemaLocation="http://maven.apache.org/POM/4.0.0 http://maven.apache.org/xsd/maven-4.0.0.xsd">
  <modelVersion>4.0.0</modelVersion>
  <groupId>org.cranio</groupId>
  <artifactId>cranio</artifactId>
  <version>0.1.0</version>
  <packaging>jar</packaging>
  <properties>
    <maven.compiler.release>11</maven.compiler.release>
    <project.build.sourceEncoding>UTF-8</project.build.sourceEncoding>
    <!-- src/test/java is a driver that pytest runs (it needs the native build and the Python runtime to
         compare with); compiled by `mvn package`, not run by surefire. -->
    <skipTests>true</skipTests>
  </properties>
  <build>
    <plugins>
      <plugin>
        <groupId>org.apache.maven.plugins</groupId>
        <artifactId>maven-compiler-plugin</artifactId>
        <version>3.13.0</version>
        <configuration>
          <release>11</release>
          <compilerArgs><arg>-Xlint:all</arg><arg>-Werror</arg></compilerArgs>
        </configuration>
      </plugin>
    </plugins>
  </build>
</project>
